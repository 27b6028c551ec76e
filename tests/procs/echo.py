"""Test process: republishes every valid stream message of vehicle ``src`` under vehicle ``dst``,
and answers SIVIA jobs as a worker whose partial subpaving is the job's own boxes (identity)."""

from __future__ import annotations

import sys

from shared.protocol import keys
from shared.protocol.messages import SiviaJob, SiviaResult
from shared.transport.bus import Request
from shared.transport.service import Service, ServiceConfig


class EchoConfig(ServiceConfig):
    src: str = "a"
    dst: str = "b"


class Echo(Service):
    name = "echo"
    config_model = EchoConfig

    def setup(self) -> None:
        cfg: EchoConfig = self.config  # type: ignore[assignment]
        for stream, model in keys.STREAMS.items():
            pub = self.bus.publisher(keys.stream(cfg.dst, stream), model, block=True)
            self.bus.subscribe(
                keys.stream(cfg.src, stream), model, lambda m, _k, pub=pub: self._relay(m, pub)
            )
        self.bus.queryable(keys.sivia_job_queryable(f"echo{cfg.instance}"), self._job)

    def _relay(self, msg, pub) -> None:
        self.counters.inc("in")
        pub.put(msg)
        self.counters.inc("out")

    def _job(self, req: Request) -> SiviaResult:
        job = req.decode(SiviaJob)
        self.counters.inc("jobs")
        return SiviaResult(t=job.t, job_id=job.job_id, worker=f"echo{self.config.instance}", boxes=job.boxes)


if __name__ == "__main__":
    sys.exit(Echo.main())
