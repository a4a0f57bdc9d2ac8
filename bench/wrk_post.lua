-- wrk: POST the file named by $BODY (as $CONTENT_TYPE, JSON by default; $METHOD=GET: no body);
-- at the end one line "RESULT {...}" for bench/peers.py and bench/profile.py
local f = assert(io.open(os.getenv("BODY"), "rb"))
wrk.method = os.getenv("METHOD") or "POST"
if wrk.method == "POST" then wrk.body = f:read("*a") end
f:close()
wrk.headers["Content-Type"] = os.getenv("CONTENT_TYPE") or "application/json"

function done(summary, latency, requests)
  local e = summary.errors
  io.write(string.format(
    'RESULT {"requests": %d, "seconds": %.3f, "rps": %.2f, "p50_us": %d, "p99_us": %d, ' ..
    '"err_connect": %d, "err_read": %d, "err_write": %d, "err_status": %d, "err_timeout": %d}\n',
    summary.requests, summary.duration / 1e6, summary.requests / (summary.duration / 1e6),
    latency:percentile(50), latency:percentile(99),
    e.connect, e.read, e.write, e.status, e.timeout))
end
