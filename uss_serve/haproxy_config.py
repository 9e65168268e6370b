"""The HAProxy configuration of a fleet: N `uss-serve` replicas behind one address, with session affinity.

A session lives in one replica's process (its memory bank), so the balancer routes by the session:
- a new session (a WebSocket without a session header, `POST /v1/sessions`) goes to the ready replica with
  the fewest connections (`balance leastconn`; a robot holds one WebSocket, so that is the fewest robots);
- every later call goes to the replica its id names: ids are `REPLICA-hex` (`uss-serve --replica`), read
  from the path of HTTP calls (`/v1/sessions/ID/...`) and from the `X-USS-Session-Id` header of a
  WebSocket handshake that will resume (`uss_client.connection` sends it on every reconnect);
- a replica whose `/v2/health/ready` is not 200 takes no new sessions but still gets the calls of the
  sessions it holds (`option persist`: a draining replica serves them until its clients have moved), and a
  connection that cannot be made is sent to another replica at once (`option redispatch`): a robot whose
  replica died lands on a live one, where its client re-creates the session.

`deploy/haproxy.cfg` is `render()` for two replicas on 8001 and 8002 behind 8000 (a test keeps them equal).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Replica:
    name: str  # `uss-serve --replica NAME`, and the HAProxy server's name
    host: str
    port: int


# Health checks: every 500 ms, down after 2 failures (~1 s), up again after 1 success.
CHECK = "check inter 500ms fall 2 rise 1"


def render(replicas: list[Replica], bind: str = "127.0.0.1:8000") -> str:
    servers = "\n".join(f"    server {r.name} {r.host}:{r.port} {CHECK}" for r in replicas)
    routes = "\n".join(f"    use-server {r.name} if {{ var(txn.replica) -m str {r.name} }}" for r in replicas)
    return f"""# uss-serve fleet: {len(replicas)} replicas behind {bind}, with session affinity (docs/FLEET.md).
# Written by uss_serve.haproxy_config.render(); `uss-fleet` writes its own for N replicas.
global
    maxconn 4096

defaults
    mode http
    timeout connect 1s
    timeout client 30s
    timeout server 30s
    # A robot's WebSocket is a tunnel once upgraded; its client pings every 2 s.
    timeout tunnel 1h
    # A connection that cannot be made (a replica killed), or a handshake a draining replica refuses (503),
    # goes to another replica, at once.
    retries 2
    option redispatch 1
    retry-on conn-failure empty-response 503

frontend uss
    bind {bind}
    default_backend replicas

backend replicas
    balance leastconn
    option httpchk GET /v2/health/ready
    http-check expect status 200
    # The replica a session lives on: its id's prefix, from the path of an HTTP call on the session or the
    # header of a WebSocket handshake that resumes it. Such a call goes there even when its health check
    # fails (`option persist`): a draining replica still serves the sessions it holds. One that cannot be
    # reached (killed) is redispatched to a live replica, where the client re-creates its session.
    option persist
    http-request set-var(txn.replica) path,field(4,/),field(1,-) if {{ path_beg /v1/sessions/ }}
    http-request set-var(txn.replica) req.hdr(x-uss-session-id),field(1,-) if {{ req.hdr(x-uss-session-id) -m found }}
{routes}
{servers}
"""


def local_replicas(count: int, base_port: int) -> list[Replica]:
    """`count` replicas r1..rN on 127.0.0.1, ports base_port, base_port + 1, ..."""
    return [Replica(f"r{i + 1}", "127.0.0.1", base_port + i) for i in range(count)]
