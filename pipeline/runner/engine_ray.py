"""``--engine ray``: the tasks of ``batch`` and ``ablation`` on a Ray cluster.

Each :class:`~pipeline.runner.engine.Task` becomes a Ray task with the CPUs (and GPU) it needs; a
task that needs others gets their results as arguments, so Ray starts it once they are done (the
upstream stages an ablation's runs share run once, and the runs wait for them). Tasks run the same
functions as the local engine, in a fresh worker process each.

What every node must see, at the same path (checked before anything runs, and again by each task):
the workspace folder (the batch's ``--out``, the ablation's workspace; the driver writes a marker
file ``<root>/ray/marker.json`` there and a probe task on each node reads it) and this project with
its ``.venv`` (a digest of ``pipeline/*.py`` must match the driver's). Relative paths in configs
resolve against the driver's working folder, which a task enters when its node has it.

A lost node: Ray retries its tasks elsewhere (``max_retries``); a retried task resumes, because
every stage and run resumes from its checkpoint and skips what is stored (atomically, by key).
Stage jobs started by a task end with it (``POI_JOB_DIE_WITH_PARENT``, see ``job_worker.py``), and
a retry on another host marks the lost attempt's jobs failed, so no job runs twice.

In ``<root>/ray/``: ``marker.json``, ``tasks/<task>.json`` (each attempt: node, pid, state, times),
``logs/<task>.log`` (what the task printed) and ``summary.json`` (what ran where).
Ray is optional: it is imported only here, inside functions (``pip install -r requirements-ray.txt``).
"""
from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import json
import os
import socket
import sys
import time
import traceback
import uuid
from pathlib import Path

from ..core.atomic import write_json_atomic
from ..core.errors import PoIError
from .engine import Task, read_progress, slug

PROJECT_ROOT = Path(__file__).resolve().parents[2]  # the folder that holds the ``pipeline`` package
FOLDER = "ray"
MARKER = "marker.json"
# Thread settings a task takes from the driver (Ray sets OMP_NUM_THREADS to a task's CPU count):
# the same settings as a local run, so that results agree to the digit.
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")
INSTALL_HINT = "install it with `.venv/bin/python -m pip install -r requirements-ray.txt` (bash scripts/setup_env.sh does)"


class RayTaskFailed(PoIError):
    """A task's error, as one picklable line (the original class may not survive pickling)."""


def ray_available() -> bool:
    if "ray" in sys.modules and sys.modules["ray"] is None:  # blocked
        return False
    try:
        return importlib.util.find_spec("ray") is not None
    except (ImportError, ValueError):
        return False


def require_ray() -> None:
    if not ray_available():
        raise PoIError(f"--engine ray needs the ray package, which {sys.executable} does not have: {INSTALL_HINT}")


def code_digest(root=PROJECT_ROOT) -> str:
    """A digest of the pipeline's Python files (what a node runs must be what the driver runs)."""
    h = hashlib.sha256()
    base = Path(root) / "pipeline"
    for p in sorted(base.rglob("*.py")):
        h.update(str(p.relative_to(base)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _now() -> float:
    return round(time.time(), 3)


# ------------------------------------------------------------------------------- inside a task

def _node() -> dict:
    import ray

    return {"node_ip": ray.util.get_node_ip_address(), "node_id": ray.get_runtime_context().get_node_id(),
            "host": socket.gethostname(), "pid": os.getpid()}


def _record_attempt(path: Path, run: str, node: dict) -> dict:
    """Append this attempt to the task's record (a record of an earlier driver run starts afresh);
    an earlier attempt still marked running was lost with its node or worker."""
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        rec = None
    if not rec or rec.get("run") != run:
        rec = {"run": run, "attempts": []}
    for a in rec["attempts"]:
        if a.get("state") == "running":
            a["state"] = "lost"
    rec["attempts"].append({"attempt": len(rec["attempts"]) + 1, **node, "state": "running", "started": _now()})
    write_json_atomic(path, rec)
    return rec


def _finish_attempt(path: Path, rec: dict, state: str, error: str = "") -> None:
    a = rec["attempts"][-1]
    a.update(state=state, ended=_now(), seconds=round(time.time() - a["started"], 1))
    if error:
        a["error"] = error
    write_json_atomic(path, rec)


def fence_lost_jobs(workspace, lost_host: str) -> list[str]:
    """Mark the background jobs of ``workspace`` that still read as running on ``lost_host`` (a
    node that left the cluster, on another machine: their process cannot be checked from here)
    as failed, so that the retried stage resumes them from their checkpoint instead of waiting
    for them. Returns the job folders marked."""
    from ..workspace.job import STATUS_FILE, read_status, write_job_json

    marked = []
    for status_file in sorted(Path(workspace).glob(f"jobs/*/{STATUS_FILE}")):
        workdir = status_file.parent
        try:
            st = read_status(workdir)
        except PoIError:
            continue
        if st.active and st.host == lost_host and st.host != socket.gethostname():
            raw = json.loads(status_file.read_text())
            raw.update(state="failed", error=f"its node ({lost_host}) left the Ray cluster; resumed elsewhere")
            write_job_json(workdir / STATUS_FILE, raw)
            marked.append(str(workdir))
    return marked


def execute(spec: dict, *need_values):
    """The Ray task: check the shared folder, record the attempt, run the task function with the
    driver's thread settings and working folder (the stages given the Blender adapters, as the command
    line gives them), output to the task's log."""
    from ..blender.adapters import install as install_blender_adapters

    install_blender_adapters()
    folder = Path(spec["folder"])
    node = _node()
    try:
        seen = json.loads((folder / MARKER).read_text()).get("token")
    except (OSError, ValueError):
        seen = None
    if seen != spec["token"]:
        raise RayTaskFailed(f"node {node['node_ip']} ({node['host']}) cannot see the workspace folder "
                            f"{folder.parent}: {folder / MARKER} is not there; --engine ray needs the workspaces on a "
                            "folder every node sees at the same path")
    record = folder / "tasks" / f"{slug(spec['name'])}.json"
    rec = _record_attempt(record, spec["token"], node)
    for k, v in spec["env"].items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    os.environ["POI_JOB_DIE_WITH_PARENT"] = str(os.getpid())  # stage jobs end with this task (job_worker.py)
    if os.path.isdir(spec["cwd"]):
        os.chdir(spec["cwd"])
    log_path = folder / "logs" / f"{slug(spec['name'])}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a", buffering=1) as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        print(f"--- {spec['name']}: attempt {len(rec['attempts'])} on {node['node_ip']} ({node['host']}), "
              f"pid {node['pid']}", flush=True)
        lost = [a for a in rec["attempts"][:-1] if a.get("state") == "lost"]
        if lost and spec.get("progress"):
            for job in fence_lost_jobs(spec["progress"], lost[-1]["host"]):
                print(f"job {job} was running on the lost node: marked failed, it resumes here", flush=True)
        try:
            result = spec["func"](*spec["args"], needs=dict(zip(spec["needs"], need_values)))
        except BaseException as exc:
            traceback.print_exc()
            message = " ".join(str(exc).split()) or type(exc).__name__
            _finish_attempt(record, rec, "failed", message)
            if isinstance(exc, PoIError):
                raise RayTaskFailed(message) from None
            raise
    _finish_attempt(record, rec, "done")
    return result


def _make_probe():
    """The node check, defined here so that Ray ships it by value: it runs even on a node that
    cannot import this project."""

    def probe(marker: str, token: str, root: str) -> dict:
        import hashlib as _h
        import json as _j
        import os as _o
        import socket as _s
        from pathlib import Path as _P

        import ray as _ray

        out = {"node_ip": _ray.util.get_node_ip_address(), "host": _s.gethostname(), "marker": False, "code": None}
        try:
            out["marker"] = _j.loads(_P(marker).read_text()).get("token") == token
        except (OSError, ValueError) as exc:
            out["marker_error"] = type(exc).__name__
        base = _P(root) / "pipeline"
        if base.is_dir():
            h = _h.sha256()
            for p in sorted(base.rglob("*.py")):
                h.update(str(p.relative_to(base)).encode())
                h.update(p.read_bytes())
            out["code"] = h.hexdigest()[:16]
        out["venv"] = _o.path.isdir(_o.path.join(root, ".venv")) or None
        return out

    return probe


# ------------------------------------------------------------------------------- the driver

class RayEngine:
    """Runs tasks on the Ray cluster at ``address`` (``auto``: ``$RAY_ADDRESS`` or the cluster
    started on this machine with ``ray start``; ``local``: a private one-machine Ray)."""

    name = "ray"

    def __init__(self, address: str | None = None, max_retries: int = 3, poll_s: float = 1.0,
                 progress_every_s: float = 10.0, stream=None):
        require_ray()
        self.address = address or "auto"
        self.max_retries = int(max_retries)
        self.poll_s = poll_s
        self.progress_every_s = progress_every_s
        self.stream = stream
        self.summary: dict = {}

    def say(self, text: str) -> None:
        print(f"[ray] {text}", file=self.stream or sys.stdout, flush=True)

    # -- connection and node checks
    def _connect(self):
        import logging

        import ray

        env = {k: v for k, v in os.environ.items() if k.startswith("POI_") and k != "POI_JOB_DIE_WITH_PARENT"}
        env["PYTHONPATH"] = str(PROJECT_ROOT)
        try:
            ray.init(address=self.address, runtime_env={"env_vars": env}, log_to_driver=False,
                     logging_level=logging.WARNING, namespace="poi")
        except Exception as exc:  # ConnectionError, AuthenticationError, ...: one line
            raise PoIError(f"--engine ray: cannot connect to the Ray cluster at {self.address!r} "
                           f"({type(exc).__name__}: {' '.join(str(exc).split())[:400]}); start one with "
                           "`ray start --head` (README: batch and ablation on a Ray cluster)") from None
        return ray

    def _check_nodes(self, ray, folder: Path, token: str) -> list[dict]:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        nodes = [n for n in ray.nodes() if n.get("Alive")]
        probe = ray.remote(num_cpus=0, max_retries=0)(_make_probe())
        refs = {n["NodeID"]: probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False))
                .remote(str(folder / MARKER), token, str(PROJECT_ROOT)) for n in nodes}
        ready, _ = ray.wait(list(refs.values()), num_returns=len(refs), timeout=180)
        alive = {n["NodeID"] for n in ray.nodes() if n.get("Alive")}
        nodes = [n for n in nodes if n["NodeID"] in alive]  # a node that left meanwhile is no problem
        mine = code_digest()
        problems = []
        for n in nodes:
            where = f"node {n.get('NodeManagerAddress')} ({n.get('NodeManagerHostname')})"
            ref = refs[n["NodeID"]]
            if ref not in ready:
                problems.append(f"{where} did not answer the workspace check within 180 s")
                continue
            try:
                info = ray.get(ref)
            except Exception as exc:
                problems.append(f"{where} failed the workspace check ({type(exc).__name__})")
                continue
            n["probe"] = info
            if not info["marker"]:
                problems.append(f"{where} cannot see the workspace folder {folder.parent} ({folder / MARKER} is not "
                                "there)")
            if info["code"] is None:
                problems.append(f"{where} has no copy of this project at {PROJECT_ROOT}")
            elif info["code"] != mine:
                problems.append(f"{where} has another version of this project at {PROJECT_ROOT}")
        if problems:
            raise PoIError("; ".join(problems) + ". With --engine ray every node must see the workspace folder and "
                           "this project (with its .venv) at the same paths as the driver (a shared folder: "
                           "README, 'Batch and ablation on a Ray cluster')")
        return nodes

    def _fit(self, tasks: list[Task], nodes: list[dict]) -> dict:
        """Per task ``(cpus, gpus)`` that some node can give: more CPUs than the largest node has
        are reduced to its count (said once); a GPU that no node has is an error."""
        largest = max((n.get("Resources", {}).get("CPU", 0.0) for n in nodes), default=0.0)
        has_gpu = any(n.get("Resources", {}).get("GPU", 0.0) >= 1 for n in nodes)
        if largest < 1:
            raise PoIError("--engine ray: no node of the cluster offers a CPU (ray start --num-cpus)")
        out, said = {}, False
        for t in tasks:
            if t.gpus and not has_gpu:
                raise PoIError(f"task {t.name} needs a GPU (its config asks for CUDA) but no node of the cluster has "
                               "one; start a node with a GPU or set the devices to cpu")
            cpus = min(float(t.cpus), largest)
            if cpus < t.cpus and not said:
                self.say(f"tasks ask for {t.cpus:g} CPUs (scr.threads) but the largest node has {largest:g}: "
                         f"each reserves {largest:g}")
                said = True
            out[t.name] = (cpus, float(t.gpus))
        return out

    # -- running
    def run(self, tasks: list[Task], root, on_result=None) -> dict:
        ray_mod = None
        root = Path(root).resolve()
        folder = root / FOLDER
        token = uuid.uuid4().hex
        write_json_atomic(folder / MARKER, {"token": token, "driver": socket.gethostname(), "created": _now()})
        try:
            ray_mod = self._connect()
            nodes = self._check_nodes(ray_mod, folder, token)
            self.say(f"{len(nodes)} node(s): " + ", ".join(
                f"{n['NodeManagerAddress']} ({n.get('Resources', {}).get('CPU', 0):g} CPU"
                + (f", {n['Resources']['GPU']:g} GPU" if n.get("Resources", {}).get("GPU") else "") + ")"
                for n in nodes) + f"; workspaces under {root}")
            resources = self._fit(tasks, nodes)
            return self._run(ray_mod, tasks, resources, folder, token, on_result)
        finally:
            if ray_mod is not None:
                ray_mod.shutdown()

    def _run(self, ray, tasks, resources, folder: Path, token: str, on_result) -> dict:
        remote = ray.remote(max_calls=1)(execute)  # a fresh worker process per task
        env = {k: os.environ.get(k) for k in THREAD_VARS}
        refs, names = {}, {}
        for t in tasks:
            spec = {"name": t.name, "func": t.func, "args": t.args, "needs": list(t.needs), "folder": str(folder),
                    "token": token, "cwd": os.getcwd(), "env": env, "progress": t.progress}
            cpus, gpus = resources[t.name]
            ref = remote.options(num_cpus=cpus, num_gpus=gpus, max_retries=self.max_retries, retry_exceptions=False,
                                 name=f"poi:{t.name}").remote(spec, *[refs[n] for n in t.needs])
            refs[t.name], names[ref] = ref, t.name
        self.say(f"submitted {len(tasks)} task(s): " + ", ".join(t.name for t in tasks))
        by_name = {t.name: t for t in tasks}
        results, errors = {}, {}
        seen: dict = {}
        pending = list(refs.values())
        while pending:
            ready, pending = ray.wait(pending, num_returns=len(pending), timeout=self.poll_s)
            self._show(by_name, folder, seen, finished=set(results) | set(errors))
            for ref in ready:
                name = names[ref]
                try:
                    results[name] = ray.get(ref)
                except Exception as exc:  # the task's own error, or its retries used up
                    cause = getattr(exc, "cause", None) or exc
                    errors[name] = cause
                    self.say(f"{name}: failed: {' '.join(str(cause).split())[:300]}")
                    continue
                rec = self._record(folder, name)
                last = (rec.get("attempts") or [{}])[-1]
                self.say(f"{name}: done on {last.get('node_ip', '?')} in {last.get('seconds', 0):.0f} s")
                if on_result is not None:
                    on_result(name, results[name])
        self._summary(tasks, folder)
        if errors:
            name, err = next(iter(errors.items()))
            if isinstance(err, PoIError):
                raise PoIError(" ".join(str(err).split())) from None
            raise PoIError(f"task {name} failed on the cluster: {type(err).__name__}: {' '.join(str(err).split())[:400]}"
                           f" (its log: {folder / 'logs' / (slug(name) + '.log')})") from None
        return {t.name: results[t.name] for t in tasks}

    @staticmethod
    def _record(folder: Path, name: str) -> dict:
        try:
            return json.loads((folder / "tasks" / f"{slug(name)}.json").read_text())
        except (OSError, ValueError):
            return {}

    def _show(self, tasks: dict, folder: Path, seen: dict, finished: set) -> None:
        """Print what changed: a task started (or restarted after a lost attempt), and every
        ``progress_every_s`` (or on a new stage) the stage, iteration and ETA of each running task."""
        from ..workspace.job import format_duration

        now = time.monotonic()
        for name, t in tasks.items():
            if name in finished:
                continue
            rec = self._record(folder, name)
            attempts = rec.get("attempts") or []
            if not attempts:
                continue
            st = seen.setdefault(name, {"attempts": 0, "stage": None, "shown": 0.0})
            last = attempts[-1]
            if len(attempts) != st["attempts"]:
                st["attempts"] = len(attempts)
                if len(attempts) == 1:
                    self.say(f"{name}: started on {last['node_ip']} ({last['host']})")
                else:
                    prev = attempts[-2]
                    self.say(f"{name}: attempt {len(attempts)} on {last['node_ip']} ({last['host']}); attempt "
                             f"{len(attempts) - 1} on {prev['node_ip']} was {prev.get('state')} (node or worker gone): "
                             "resuming from its checkpoints")
            if last.get("state") != "running" or not t.progress:
                continue
            p = read_progress(t.progress)
            if not p:
                continue
            if p["stage"] != st["stage"] or now - st["shown"] >= self.progress_every_s:
                st["stage"], st["shown"] = p["stage"], now
                text = f"{name} on {last['node_ip']}: {p['stage']}"
                if p.get("total"):
                    text += f" {p['step']}/{p['total']} ({100 * p['step'] / p['total']:.0f}%)"
                    if p.get("eta") is not None:
                        text += f" ETA {format_duration(p['eta'])}"
                self.say(text)

    def _summary(self, tasks: list[Task], folder: Path) -> None:
        """What ran where: every attempt of every task (node, state, seconds), printed and saved."""
        rows = []
        for t in tasks:
            rec = self._record(folder, t.name)
            rows.append({"task": t.name, "attempts": rec.get("attempts", [])})
        per_node: dict = {}
        for r in rows:
            for a in r["attempts"]:
                if a.get("state") == "done":
                    per_node.setdefault(f"{a['node_ip']} ({a['host']})", []).append(r["task"])
        self.summary = {"tasks": rows, "nodes": per_node}
        write_json_atomic(folder / "summary.json", self.summary)
        width = max([len(r["task"]) for r in rows] + [4])
        self.say("what ran where:")
        for r in rows:
            parts = [f"{a['node_ip']} {a.get('state')} {a.get('seconds', 0) or 0:.0f} s" for a in r["attempts"]]
            self.say(f"  {r['task']:<{width}}  " + (" -> ".join(parts) if parts else "did not start"))
        for node, names in per_node.items():
            self.say(f"  {node}: {len(names)} task(s)")
        self.say(f"records: {folder}")
