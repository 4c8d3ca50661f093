"""calibrate and profile past one machine (issue 21 §2), and calibration of long recordings (§5).

The shared NGSIM I-80 table replicated to ``--drivers`` drivers (ids suffixed ``#k``), calibrated
and profiled:

- on the local process pool and on a local Ray instance with the same worker count: wall-time
  ratio Ray/local (target ≤ 1.15), and byte-identical outputs (profiles.xml/json; the profiled
  model's style vectors and driver ids);
- on Ray with 1 and 2 workers: speed-up (target ≥ 1.7);
- peak memory of any one worker process (target ≤ 1 GiB) as its PSS (proportional set size: each
  page shared by n processes counts 1/n in each), beside its RSS (every shared page counted in
  full). A forked pool worker's RSS counts every page of the parent it still shares (the parent's
  imports, table and model), so the workers' RSS sum to more than the machine holds; Ray's
  workers share the object store's pages the same way. PSS sums to what the processes use;
- a Ray worker SIGKILLed mid-run (calibrate): the profiles files still complete and identical;
- long recordings: the NGSIM pairs joined ``--join`` at a time into one long recording per driver
  (one episode of several stretches behind different leaders, 5–12 min each), calibrated on the
  local pool: time per row against the same rows calibrated as separate pairs (target ≤ 1.5).

``run(...) -> dict`` does the work (for benchmarks/scale.py); ``__main__`` prints it.

    python benchmarks/scale_cluster.py [--drivers 1400] [--workers 2] [--model ngsim_model.pt]
    python benchmarks/scale_cluster.py --drivers 8 --maxiter 3 --steps 5 --long-pairs 4 --join 2   # a quick check

The profile part needs a Style BC model of the NGSIM drivers (the shared artefact
``ngsim_model.pt``); without ``--model`` a small one is trained here (2 epochs, no closed loop:
timings then cover the one-step loss only; say which). Timings on a shared machine are noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd

from driverstyle.calibrate import calibrate, write_profiles
from driverstyle.importers import import_ngsim

DEFAULT_NGSIM = Path(__file__).resolve().parents[1] / "data/ngsim_i80_0400_0415_pairs.parquet"
_SETTINGS = {"maxiter": 60}  # calibrate's optimiser generations in this run (60: calibrate's default)


def replicate(table: pd.DataFrame, drivers: int) -> pd.DataFrame:
    """``table`` copied until it has ``drivers`` drivers (ids suffixed ``#k``), the first ``drivers``."""
    ids = sorted(table["driver_id"].astype(str).unique())
    copies = []
    for k in range(-(-drivers // len(ids))):
        copies.append(table.assign(driver_id=table["driver_id"].astype(str) + f"#{k}", episode_id=table["episode_id"].astype(str) + f"#{k}"))
    out = pd.concat(copies, ignore_index=True)
    keep = sorted(out["driver_id"].unique(), key=lambda d: (int(d.rsplit("#", 1)[1]), d))[:drivers]
    return out[out["driver_id"].isin(set(keep))].reset_index(drop=True)


def join_pairs(table: pd.DataFrame, join: int) -> pd.DataFrame:
    """Long recordings: every ``join`` consecutive NGSIM pairs become one driver's one episode,
    each pair's rows following the previous pair's in time (a new leader at each join). The
    platoon columns go (``vehicle_id``, ``leader_id``, ``recording``: one car per episode, and
    the joined clock is no recording's own)."""
    table = table.drop(columns=[c for c in ("vehicle_id", "leader_id", "recording") if c in table.columns])
    frames = []
    for i, (_, ep) in enumerate(table.groupby("episode_id", sort=True)):
        frames.append((i // join, ep.sort_values("t")))
    out, clock = [], {}
    for g, ep in frames:
        t0 = clock.get(g, 0.0)
        dt = float(np.round(ep["t"].iloc[1] - ep["t"].iloc[0], 9))
        t = np.round(t0 + np.arange(len(ep)) * dt, 9)
        clock[g] = float(t[-1] + dt)
        out.append(ep.assign(driver_id=f"long{g:03d}", episode_id=f"long{g:03d}", t=t))
    return pd.concat(out, ignore_index=True)


class PeakMemory:
    """Peak PSS and RSS (bytes) of any one worker process, sampled every ``every`` s in a thread:
    the children of this process (local pool) or Ray's worker processes (``ray::`` names)."""

    def __init__(self, *, ray: bool, every: float = 0.5) -> None:
        import psutil

        self._psutil, self.ray, self.every = psutil, ray, every
        self.peak = 0  # PSS
        self.peak_rss = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def _workers(self):
        ps = self._psutil
        if not self.ray:
            return ps.Process().children(recursive=True)
        found = []
        for p in ps.process_iter(["name", "cmdline"]):
            name, cmd = p.info["name"] or "", " ".join(p.info["cmdline"] or [])
            if name.startswith("ray::") or "default_worker.py" in cmd:
                found.append(p)
        return found

    def _loop(self) -> None:
        while not self._stop.is_set():
            for p in self._workers():
                try:
                    info = p.memory_full_info()  # reads /proc/PID/smaps_rollup: PSS beside RSS
                    self.peak, self.peak_rss = max(self.peak, info.pss), max(self.peak_rss, info.rss)
                except (self._psutil.NoSuchProcess, self._psutil.AccessDenied):
                    pass
            self._stop.wait(self.every)

    def __enter__(self) -> "PeakMemory":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def _kill_one_ray_worker_after(seconds: float, killed: list) -> threading.Thread:
    """SIGKILL one Ray worker process running a driver's task, ``seconds`` after start."""
    import psutil

    def go() -> None:
        deadline = time.perf_counter() + seconds
        while time.perf_counter() < deadline or not killed:
            time.sleep(0.2)
            if time.perf_counter() < deadline:
                continue
            for p in psutil.process_iter(["name"]):
                if (p.info["name"] or "").startswith("ray::_ray_call"):
                    os.kill(p.pid, signal.SIGKILL)
                    killed.append(p.pid)
                    return
            if time.perf_counter() > deadline + 600:
                return

    thread = threading.Thread(target=go, daemon=True)
    thread.start()
    return thread


def _timed(fn):
    t0 = time.perf_counter()
    value = fn()
    return value, time.perf_counter() - t0


def _calibrate_files(table, folder: Path, name: str, **kwargs) -> tuple[bytes, float, "PeakMemory"]:
    kwargs.setdefault("maxiter", _SETTINGS["maxiter"])
    with PeakMemory(ray=kwargs.get("ray") is not None) as mem:
        profiles, wall = _timed(lambda: calibrate(table, progress=False, **kwargs))
    xml, js = write_profiles(profiles, folder / f"{name}.xml")
    return xml.read_bytes() + js.read_bytes(), wall, mem


def run(*, drivers: int = 1400, workers: int = 2, ngsim: Path = DEFAULT_NGSIM, model: Path | None = None,
        join: int = 10, long_pairs: int = 40, parts: tuple[str, ...] = ("calibrate", "profile", "kill", "long"),
        maxiter: int = 60, steps: int = 60) -> dict:
    """Every measurement of this benchmark (see the module doc); ``parts`` picks some."""
    import ray

    from driverstyle.learn.model import TrainConfig, load
    from driverstyle.learn.profile import profile
    from driverstyle.learn.train import train

    from driverstyle.learn.profile import ProfileConfig

    _SETTINGS["maxiter"] = maxiter
    pconfig = ProfileConfig(steps=steps)
    base = import_ngsim(ngsim).table
    table = replicate(base, drivers)
    out: dict = {"drivers": int(table["driver_id"].nunique()), "rows": len(table), "workers": workers}
    ray_cpus = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
    with tempfile.TemporaryDirectory(prefix="scale-cluster-") as tmp:
        tmp = Path(tmp)
        if "calibrate" in parts or "kill" in parts:
            local, t_local, mem_local = _calibrate_files(table, tmp, "local", workers=workers)
            out["calibrate_local_s"] = t_local
            out["calibrate_local_peak_worker_gib"], out["calibrate_local_peak_worker_rss_gib"] = mem_local.peak / 2**30, mem_local.peak_rss / 2**30
        if "calibrate" in parts:
            timings = {}
            for n in (1, workers) if workers > 1 else (1,):
                ray.init(num_cpus=n, **ray_cpus)
                try:
                    files, timings[n], mem = _calibrate_files(table, tmp, f"ray{n}", workers=n, ray="local")
                finally:
                    ray.shutdown()
                out[f"calibrate_ray{n}_identical"] = files == local
                out[f"calibrate_ray{n}_peak_worker_gib"], out[f"calibrate_ray{n}_peak_worker_rss_gib"] = mem.peak / 2**30, mem.peak_rss / 2**30
            out["calibrate_ray_s"] = timings[workers]
            out["calibrate_ray_over_local"] = timings[workers] / t_local
            out["calibrate_ray_speedup_1_to_2"] = timings[1] / timings[workers] if workers > 1 else None
        if "kill" in parts:
            killed: list = []
            ray.init(num_cpus=workers, **ray_cpus)
            try:
                _kill_one_ray_worker_after(max(5.0, 0.3 * out.get("calibrate_ray_s", t_local)), killed)
                files, _, _ = _calibrate_files(table, tmp, "killed", workers=workers, ray="local")
            finally:
                ray.shutdown()
            out["kill_worker_killed"] = bool(killed)
            out["kill_identical"] = files == local
        if "profile" in parts:
            if model is not None:
                m, out["profile_model"] = load(model), str(model)
            else:
                m = train(base, config=TrainConfig(epochs=2, seed=0), progress=False)
                out["profile_model"] = "trained here: 2 epochs, one-step loss only (no closed loop)"
            with PeakMemory(ray=False) as mem:
                local_p, t_local_p = _timed(lambda: profile(m, table, workers=workers, config=pconfig))
            out["profile_local_s"] = t_local_p
            out["profile_local_peak_worker_gib"], out["profile_local_peak_worker_rss_gib"] = mem.peak / 2**30, mem.peak_rss / 2**30
            timings = {}
            for n in (1, workers) if workers > 1 else (1,):
                ray.init(num_cpus=n, **ray_cpus)
                try:
                    with PeakMemory(ray=True) as mem:
                        got, timings[n] = _timed(lambda: profile(m, table, workers=n, ray="local", config=pconfig))
                finally:
                    ray.shutdown()
                out[f"profile_ray{n}_identical"] = (got.profiled == local_p.profiled
                                                    and got.model.style_vectors.tobytes() == local_p.model.style_vectors.tobytes())
                out[f"profile_ray{n}_peak_worker_gib"], out[f"profile_ray{n}_peak_worker_rss_gib"] = mem.peak / 2**30, mem.peak_rss / 2**30
            out["profile_ray_over_local"] = timings[workers] / t_local_p
            out["profile_ray_speedup_1_to_2"] = timings[1] / timings[workers] if workers > 1 else None
        if "long" in parts:
            pairs = base[base["episode_id"].isin(sorted(base["episode_id"].unique())[:long_pairs])]
            joined = join_pairs(pairs, join)
            _, t_pairs = _timed(lambda: calibrate(pairs, workers=workers, maxiter=maxiter, progress=False))
            _, t_long = _timed(lambda: calibrate(joined, workers=workers, maxiter=maxiter, progress=False))
            minutes = joined.groupby("driver_id")["t"].max() / 60
            out.update({
                "long_pairs": int(pairs["episode_id"].nunique()), "long_drivers": int(joined["driver_id"].nunique()),
                "long_minutes_min": float(minutes.min()), "long_minutes_max": float(minutes.max()),
                "pairs_ms_per_row": 1e3 * t_pairs / len(pairs), "long_ms_per_row": 1e3 * t_long / len(joined),
            })
            out["long_over_pairs_per_row"] = out["long_ms_per_row"] / out["pairs_ms_per_row"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drivers", type=int, default=1400, help="drivers after replication (≥ 1400 for the issue's figures)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--ngsim", type=Path, default=DEFAULT_NGSIM)
    ap.add_argument("--model", type=Path, default=None, help="Style BC model of the NGSIM drivers for profile")
    ap.add_argument("--join", type=int, default=10, help="NGSIM pairs per long recording")
    ap.add_argument("--long-pairs", type=int, default=40, help="NGSIM pairs in the long-recording comparison")
    ap.add_argument("--parts", default="calibrate,profile,kill,long", help="comma-separated: calibrate, profile, kill, long")
    ap.add_argument("--maxiter", type=int, default=60, help="calibrate's optimiser generations (60, its default; fewer: a quick check)")
    ap.add_argument("--steps", type=int, default=60, help="profile's optimiser steps per driver (60, its default)")
    args = ap.parse_args()
    result = run(drivers=args.drivers, workers=args.workers, ngsim=args.ngsim, model=args.model, join=args.join,
                 long_pairs=args.long_pairs, parts=tuple(args.parts.split(",")), maxiter=args.maxiter, steps=args.steps)
    print(json.dumps(result, indent=2))
    peaks = [v for k, v in result.items() if k.endswith("peak_worker_gib")]  # PSS
    rss = [v for k, v in result.items() if k.endswith("peak_worker_rss_gib")]
    same = [v for k, v in result.items() if k.endswith("_identical")]
    checks = {  # name → (measured, passes); None: not measured in this run
        "calibrate Ray/local ≤ 1.15": result.get("calibrate_ray_over_local"),
        "calibrate Ray 1→2 speed-up ≥ 1.7": result.get("calibrate_ray_speedup_1_to_2"),
        "profile Ray/local ≤ 1.15": result.get("profile_ray_over_local"),
        "profile Ray 1→2 speed-up ≥ 1.7": result.get("profile_ray_speedup_1_to_2"),
        "peak worker memory ≤ 1 GiB (PSS)": max(peaks) if peaks else None,
        "long recordings per row ≤ 1.5× pairs": result.get("long_over_pairs_per_row"),
    }
    for name, value in checks.items():
        if value is None:
            print(f"n/a   {name}")
            continue
        ok = value >= 1.7 if "speed-up" in name else value <= float(name.split("≤ ")[1].split("×")[0].split(" ")[0])
        print(f"{'PASS' if ok else 'FAIL'}  {name}: {value:.3g}")
    if rss:
        print(f"      peak worker RSS (shared pages in full): {max(rss):.3g} GiB")
    if same:
        print(f"{'PASS' if all(same) else 'FAIL'}  identical local vs Ray (and after a killed worker): {sum(same)}/{len(same)}")


if __name__ == "__main__":
    main()
