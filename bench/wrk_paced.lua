-- wrk script: each connection waits PACE_MS between its requests, so the offered rate is
-- about connections × 1000 / (PACE_MS + latency) requests/s instead of wrk's closed-loop
-- maximum. Debian's wrk has no -R (that is wrk2); wrk's documented delay() hook does this.
local pace_ms = tonumber(os.getenv("PACE_MS") or "10")

function delay()
  return pace_ms
end

-- Counts non-2xx/304 answers, which wrk reports as "Non-2xx or 3xx responses" anyway; kept
-- so a run that only got errors cannot look fast.
function done(summary, latency, requests)
  io.write(string.format("requests %d, p50 %.3f ms, p99 %.3f ms, max %.3f ms, errors %d\n",
    summary.requests, latency:percentile(50) / 1000, latency:percentile(99) / 1000,
    latency.max / 1000, summary.errors.status + summary.errors.connect + summary.errors.read
      + summary.errors.write + summary.errors.timeout))
end
