"""HTTP routes for operators and orchestrators: liveness, readiness, and the Prometheus metrics.

Liveness answers as soon as the process accepts connections; readiness turns 200 only once the model is
warmed up (until then sessions are refused as `not_ready`). None of these routes touches a session.
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from uss_client.protocol import ProtocolError

from uss_serve.http_codec import error_response
from uss_serve.metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE

router = APIRouter()


@router.get("/v2/health/live", summary="Liveness: the process answers")
async def live() -> JSONResponse:
    return JSONResponse({"live": True})


@router.get(
    "/v2/health/ready",
    summary="Readiness: 200 once the model is loaded and warmed up, else 503",
    responses={503: {"description": "not_ready: {code, message}"}},
)
async def ready(request: Request) -> Response:
    ops = request.app.state.operations
    if not ops.ready:
        return error_response(request, ProtocolError("not_ready", "the model is still warming up"))
    if ops.draining:  # the balancer sends no new session here; the sessions open are still served
        return error_response(request, ProtocolError("not_ready", "draining: no new sessions"))
    return JSONResponse({"ready": True})


@router.get("/metrics", summary="Prometheus metrics (text exposition format)")
async def metrics(request: Request) -> Response:
    state = request.app.state
    state.metrics.queue_depth.set(state.worker.depth)
    return Response(state.metrics.render(), media_type=METRICS_CONTENT_TYPE)
