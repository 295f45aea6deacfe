"""Reconstruction across a dask.distributed cluster, one OpenCL device per worker.

Each worker process owns one device: it advertises the resource ``opencl=1`` and picks its device
by ``FOCALSWEEP_DEVICE`` in its own environment (a pattern, as ``--device``), so several GPUs on
one host, or many hosts, each run their own engine::

    dask scheduler                                    # on one machine: tcp://HOST:8786
    FOCALSWEEP_DEVICE="NVIDIA:0" dask worker tcp://HOST:8786 --nthreads 1 --resources opencl=1
    FOCALSWEEP_DEVICE="NVIDIA:1" dask worker tcp://HOST:8786 --nthreads 1 --resources opencl=1
    focalsweep reconstruct captures/ --psf table.h5 --out recon/ --scheduler tcp://HOST:8786 --resume

A task is one capture: the worker reads it, solves it on its warm engine (kept across tasks, one
per image shape, as in a single process) and writes the output atomically (image, preview, then
the sidecar), so a task re-run after its worker died rewrites the same complete files. The client
appends one run-log line per capture as results arrive, so the log has one line per capture
whichever worker ran it. ``--scheduler local:N`` starts a LocalCluster of N worker processes here.
The dashboard (its address is printed) shows the tasks' progress.
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import ConfigError
from .reconstruct import Solvers, plan_batch, reconstruct_capture

RESOURCE = "opencl"
_STATE: dict = {}  # per worker process: its device and warm solvers


def _import_distributed():
    try:
        import distributed
    except ImportError:
        raise ConfigError("--scheduler needs dask.distributed: pip install 'focalsweep[dask]'.") from None
    return distributed


def client_for(scheduler: str):
    """A dask Client for ``local``, ``local:N`` (a LocalCluster of N one-thread worker processes,
    each offering one OpenCL device) or ``tcp://HOST:PORT`` (a running scheduler)."""
    distributed = _import_distributed()
    if scheduler == "local" or scheduler.startswith("local:"):
        n = scheduler.partition(":")[2] or "2"
        if not n.isdigit() or int(n) < 1:
            raise ConfigError(f"--scheduler {scheduler!r}: use local, local:N (N >= 1 workers) or tcp://HOST:PORT.")
        cluster = distributed.LocalCluster(n_workers=int(n), threads_per_worker=1, processes=True,
                                           resources={RESOURCE: 1}, dashboard_address=":0")
        return distributed.Client(cluster)
    if "://" not in scheduler:
        raise ConfigError(f"--scheduler {scheduler!r}: use local, local:N or a scheduler address tcp://HOST:PORT.")
    try:
        return distributed.Client(scheduler, timeout="20s")
    except OSError as exc:
        raise ConfigError(f"no dask scheduler answered at {scheduler} ({exc}); start one with `dask scheduler`.") from None


def device_workers(client) -> dict[str, float]:
    """{worker address: OpenCL devices it offers} of the workers that offer one."""
    workers = client.scheduler_info()["workers"]
    return {a: w.get("resources", {}).get(RESOURCE, 0) for a, w in workers.items() if w.get("resources", {}).get(RESOURCE)}


def _worker_solvers(plan, device_pattern, precision, fft):
    """This worker's device and the warm solvers for *plan*'s PSF and parameters (kept across tasks)."""
    from .device import select_device

    pattern = device_pattern or os.environ.get("FOCALSWEEP_DEVICE")
    key = (pattern, precision)
    if _STATE.get("device_key") != key:
        _STATE.clear()
        _STATE["device_key"], _STATE["device"] = key, select_device(pattern, precision=precision)
    skey = (plan.psf_sha256, plan.params_sha256, fft)
    solvers = _STATE.setdefault("solvers", {})
    if skey not in solvers:
        if len(solvers) >= 2:
            solvers.pop(next(iter(solvers)))
        solvers[skey] = Solvers(plan.params, _STATE["device"], fft)
    return _STATE["device"], solvers[skey]


def capture_task(plan, i: int, device_pattern=None, precision=None, fft=None, resume: bool = False) -> dict:
    """One capture on this worker (see :func:`focalsweep.reconstruct.reconstruct_capture`)."""
    dev, solvers = _worker_solvers(plan, device_pattern, precision, fft)
    rec = reconstruct_capture(plan, i, dev=dev, solvers=solvers, fft=fft, resume=resume)
    try:
        from distributed import get_worker

        rec["worker"] = get_worker().address
    except (ImportError, ValueError):
        pass
    rec["pid"] = os.getpid()
    return rec


def run_on_cluster(plan, client, *, device_pattern=None, precision=None, fft=None, resume: bool = False,
                   console=None) -> list:
    """Every capture of *plan* as a task on *client*'s device workers; the run log is written
    here, one line per capture as it finishes. Returns [(path, error)] of the failures."""
    distributed = _import_distributed()
    from rich.markup import escape
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from .io import sidecar
    from .jsonl import append_record
    from .paths import remove_temporaries

    workers = device_workers(client)
    if not workers:
        raise ConfigError(f"no worker of the cluster at {client.scheduler.address} offers an OpenCL device; start "
                          f"workers with `dask worker ADDRESS --nthreads 1 --resources {RESOURCE}=1` (nothing was "
                          "computed).")
    plan.out.mkdir(parents=True, exist_ok=True)
    if console is not None:
        console.print(f"[bold]cluster[/bold] {client.scheduler.address}: {len(workers)} device worker(s); "
                      f"dashboard {client.dashboard_link}", highlight=False)
        console.print(f"[bold]log[/bold]     {escape(str(plan.log_path))}", highlight=False)
    shared = client.scatter(plan, broadcast=True, hash=False)
    futures = {client.submit(capture_task, shared, i, device_pattern, precision, fft, resume, pure=False,
                             resources={RESOURCE: 1}, key=f"focalsweep-capture-{i}-{plan.params_sha256[:8]}"): i
               for i in range(len(plan.files))}
    failures, seen_devices = [], set()
    progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                        TimeRemainingColumn(), console=console, disable=console is None)
    with progress:
        bar = progress.add_task("captures", total=len(futures))
        for fut in distributed.as_completed(futures):
            i = futures[fut]
            try:
                rec = fut.result()
            except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker: that capture's failure, reported
                rec = plan.record(i, "failed", error=f"the task failed on the cluster ({type(exc).__name__}: {exc})")
            append_record(plan.log_path, rec)
            if rec["status"] == "ok":  # a worker killed mid-write left temporaries beside the now complete files
                t = plan.targets[i]
                for f in (t, t.with_suffix(".png"), sidecar(t)):
                    remove_temporaries(f)
            if rec.get("device") and (rec.get("worker"), rec["device"]) not in seen_devices and console is not None:
                seen_devices.add((rec.get("worker"), rec["device"]))
                progress.console.print(f"[bold]device[/bold]  {rec.get('worker', '?')}: {escape(rec['device'])}",
                                       highlight=False)
            if rec["status"] == "failed":
                failures.append((plan.files[i], rec["error"]))
                progress.console.print(f"[red]error[/red] {escape(str(plan.files[i]))}: {escape(rec['error'])}",
                                       highlight=False)
            progress.advance(bar)
    if console is not None:
        ok = len(plan.files) - len(failures)
        console.print(f"{ok} of {len(plan.files)} capture(s) done on the cluster into {escape(str(plan.out))}"
                      + (f"; [red]{len(failures)} failed[/red]" if failures else ""), highlight=False)
    return failures


def reconstruct_batch(inputs, *, psf_path, out: Path, client, depth_m=None, params: dict | None = None, tile=None,
                      device_pattern=None, precision=None, fft=None, console=None, accept_mismatch: bool = False,
                      resume: bool = False, log_path: Path | None = None) -> list:
    """:func:`focalsweep.reconstruct.run_batch` on a dask cluster: the same checks before any
    work, the same outputs, log and resume, one task per capture on *client*'s device workers."""
    plan = plan_batch(inputs, psf_path=psf_path, out=out, depth_m=depth_m, params=params or {}, tile=tile,
                      accept_mismatch=accept_mismatch, log_path=log_path)
    return run_on_cluster(plan, client, device_pattern=device_pattern, precision=precision, fft=fft, resume=resume,
                          console=console)
