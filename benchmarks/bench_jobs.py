"""Figures for the background job machinery (prints them; no assertions).

    .venv/bin/python benchmarks/bench_jobs.py

* launch latency: start_job() until the child reports ``running``;
* reporter.progress() cost per call (what a training loop pays per report);
* read_status() cost (what the UI timer pays per job and second);
* cancel latency: request until the job has checkpointed and ended (count_test, 50 ms steps).
"""
from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.workspace import job  # noqa: E402


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        latencies = []
        for i in range(5):
            workdir = tmp / f"launch{i}"
            t0 = time.perf_counter()
            job.start_job("count_test", {"steps": 1, "step_seconds": 0}, workdir, python=sys.executable)
            while job.read_status(workdir).state == "starting":
                time.sleep(0.002)
            latencies.append(time.perf_counter() - t0)
            job.wait_job(workdir)
        print(f"launch -> running: median {1000 * statistics.median(latencies):.0f} ms (5 launches)")

        reporter = job.JobReporter(tmp / "launch0", kind="bench")
        n = 2000
        t0 = time.perf_counter()
        for step in range(1, n + 1):
            reporter.progress(step, n, loss=0.5, poi_fraction=0.9)
        print(f"reporter.progress: {1e6 * (time.perf_counter() - t0) / n:.0f} us per call ({n} calls)")

        t0 = time.perf_counter()
        for _ in range(n):
            job.read_status(tmp / "launch1")
        print(f"read_status: {1e6 * (time.perf_counter() - t0) / n:.0f} us per call")

        workdir = tmp / "cancel"
        job.start_job("count_test", {"steps": 1000, "step_seconds": 0.05}, workdir, python=sys.executable)
        while job.read_status(workdir).step < 2:
            time.sleep(0.01)
        t0 = time.perf_counter()
        status = job.cancel_job(workdir)
        print(f"cancel -> {status.state}: {1000 * (time.perf_counter() - t0):.0f} ms (job checks every 50 ms)")


if __name__ == "__main__":
    main()
