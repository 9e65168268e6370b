# Sourced by scripts/evaluate_model.sh: start a served model and wait until it is ready.
#
# serve_model MODEL.onnx PORT LOG [ARG...]: start uss-serve on 127.0.0.1:PORT in the background (its pid in
# SERVER_PID, its output in LOG; ARGs go to uss-serve) and wait until it is ready; return 1 with a message if it exits first or is not ready
# within 120 s. The caller stops it (kill "$SERVER_PID") in every case.
serve_model() {
  local model=$1 port=$2 log=$3
  shift 3
  uss-serve --model "$model" --port "$port" --threads 1 "$@" > "$log" 2>&1 &
  SERVER_PID=$!
  for _ in $(seq 1 120); do
    python -c 'import sys, urllib.request; urllib.request.urlopen(sys.argv[1], timeout=2)' \
      "http://127.0.0.1:$port/v2/health/ready" 2> /dev/null && return 0
    kill -0 "$SERVER_PID" 2>/dev/null || { echo "uss-serve exited before it was ready, see $log" >&2; return 1; }
    sleep 1
  done
  echo "uss-serve was not ready within 120 s, see $log" >&2
  return 1
}
