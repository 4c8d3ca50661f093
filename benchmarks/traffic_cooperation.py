"""Learned drivers that make room, and are made room for (issue 19 §4): before and after
simulate honours SUMO's lane-change speed wishes (``driverstyle.simulate.lane_change_yield``).

    nice -n 10 python benchmarks/traffic_cooperation.py --out bench-coop \\
        [--model ngsim_model.pt --profiles ngsim_profiles.xml]     # the on-ramp with NGSIM drivers

Must show, in one run:

1. A 5×5 city grid (``build_city_grid``: 4×4 blocks of 200 m, 2 lanes, traffic lights, 800
   random trips), every car learned (a Style BC model of the built-in styles): 0 teleports and
   every trip arrives, as with SUMO's own IDM cars in the bare ``sumo``; on seed 0 before and after
   the yielding fix, and on seeds 0–4 with the default (``city_seeds``).
2. An on-ramp (``build_on_ramp``: 3,000 veh/h on a 2-lane motorway, 200 of them trucks, 500 veh/h
   from a ramp merging over a 300 m auxiliary lane), every vehicle learned (the NGSIM drivers'
   Style BC model with ``--model``, else the built-in styles'): emergency-braking warnings ≤
   those of the bare ``sumo`` with the same drivers' calibrated IDM vTypes (``--profiles``; else
   SUMO's IDM cars of the config), and 0 collisions.

Each learned run is made twice: ``cooperate=False`` (simulate as it was: a learned vehicle's
``setSpeed`` overrides SUMO's lane-change wishes) and the default. ``run(...) -> dict`` for
benchmarks/traffic.py; the machine is shared, but these figures are counts, not timings.
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from simulate import _trip_count, model_on_builtin_styles  # noqa: E402  (benchmarks/simulate.py)

from driverstyle.sim.network import bare_sumo_run, build_city_grid, build_on_ramp, parse_sumocfg  # noqa: E402

NGSIM_REFERENCE_SPEED = 29.06  # m/s, I-80's limit (65 mph): the road the NGSIM drivers learned on
FIGURES = ("inserted", "arrived", "learned", "collisions", "teleports", "emergency_braking_warnings", "lane_change_yield_steps",
           "envelope_interventions", "learned_vehicle_steps", "end")


def simulate_run(cfg: Path, model: Path, out: Path, *, cooperate: bool, reference_speed: float = 30.0, seed: int = 0) -> dict:
    """simulate (every vehicle learned, nothing recorded) in its own process (libsumo runs one
    simulation per process); run.json's counts, and the trips SUMO's tripinfo lists."""
    code = ("import sys; from driverstyle.simulate import simulate; from driverstyle.learn.model import load; "
            "simulate(sys.argv[1], load(sys.argv[2]), sys.argv[3], record='none', seed=int(sys.argv[4]), "
            "reference_speed=float(sys.argv[5]), cooperate=sys.argv[6] == '1', progress=False)")
    done = subprocess.run([sys.executable, "-c", code, str(cfg), str(model), str(out), str(seed), str(reference_speed), "1" if cooperate else "0"],
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"simulate failed on {cfg}: {done.stderr.strip().splitlines()[-1:]}")
    info = json.loads((out / "run.json").read_text())
    return {**{k: info[k] for k in FIGURES}, "trips": _trip_count(out / "tripinfo.xml")}


def bare_run(cfg: Path, seed: int = 0) -> dict:
    result = bare_sumo_run(parse_sumocfg(cfg), cfg.parent, seed=seed)
    return {k: result[k] for k in ("collisions", "teleports", "emergency_braking_warnings")} | {"trips": _trip_count(cfg.parent / "bare-tripinfo.xml")}


def city(work: Path, model: Path, *, trips: int = 800, seed: int = 0) -> dict:
    cfg = build_city_grid(work / "city", blocks=4, block_length=200.0, lanes=2, trips_until=float(trips), period=1.0, seed=seed)
    result = {"idm_bare_sumo": bare_run(cfg, seed)}
    for cooperate in (False, True):
        r = simulate_run(cfg, model, work / f"city_{'after' if cooperate else 'before'}", cooperate=cooperate, seed=seed)
        r["checks_pass"] = r["teleports"] == 0 and r["collisions"] == 0 and r["arrived"] == r["inserted"] == result["idm_bare_sumo"]["trips"]
        result["after" if cooperate else "before"] = r
    return result


def city_seeds(work: Path, model: Path, *, trips: int = 800, seeds: tuple[int, ...] = (0, 1, 2, 3, 4),
               known: dict[int, dict] | None = None) -> dict:
    """The city grid of :func:`city` on several seeds (its trips, SUMO's and simulate's), the
    default simulate against SUMO's IDM cars: per seed and summed. One seed's teleport is a
    rare event (1 in 4,000 trips before the urgent-change fix): more seeds say more. ``known``:
    seeds already run (``{"idm_bare_sumo": ..., "learned": ...}``), not run again."""
    per_seed = {}
    for seed in seeds:
        if known and seed in known:
            per_seed[seed] = known[seed]
            continue
        cfg = build_city_grid(work / f"city_seed{seed}", blocks=4, block_length=200.0, lanes=2, trips_until=float(trips), period=1.0, seed=seed)
        per_seed[seed] = {"idm_bare_sumo": bare_run(cfg, seed),
                          "learned": simulate_run(cfg, model, work / f"city_seed{seed}_learned", cooperate=True, seed=seed)}
    total = {side: {k: sum(r[side][k] for r in per_seed.values()) for k in ("trips", "teleports", "collisions", "emergency_braking_warnings")}
             for side in ("idm_bare_sumo", "learned")}
    total["learned"]["arrived"] = sum(r["learned"]["arrived"] for r in per_seed.values())
    total["learned"]["inserted"] = sum(r["learned"]["inserted"] for r in per_seed.values())
    ok = total["learned"]["teleports"] == 0 and total["learned"]["collisions"] == 0
    ok = ok and total["learned"]["arrived"] == total["learned"]["inserted"] == total["idm_bare_sumo"]["trips"]
    return {"seeds": list(seeds), "per_seed": per_seed, "total": total, "checks_pass": ok}


def on_ramp(work: Path, model: Path, *, profiles: Path | None, reference_speed: float, seed: int = 0) -> dict:
    learned_cfg = build_on_ramp(work / "ramp", seed=seed)
    if profiles is not None:
        idm_cfg = build_on_ramp(work / "ramp_profiles", seed=seed, car_type="style_all", additional=(profiles,))
        reference = "calibrated IDM vTypes (bare sumo)"
    else:
        idm_cfg, reference = learned_cfg, "the config's IDM cars (bare sumo)"
    result = {"reference": reference, "idm_bare_sumo": bare_run(idm_cfg, seed)}
    for cooperate in (False, True):
        r = simulate_run(learned_cfg, model, work / f"ramp_{'after' if cooperate else 'before'}", cooperate=cooperate,
                         reference_speed=reference_speed, seed=seed)
        r["checks_pass"] = r["collisions"] == 0 and r["emergency_braking_warnings"] <= result["idm_bare_sumo"]["emergency_braking_warnings"]
        result["after" if cooperate else "before"] = r
    return result


def run(out: Path, *, model: Path | None = None, profiles: Path | None = None, styles_model: Path | None = None, trips: int = 800,
        seed: int = 0, city_seed_list: tuple[int, ...] = (0, 1, 2, 3, 4)) -> dict:
    """Both experiments (the city grid on one seed before and after the fix, and on
    ``city_seed_list`` with the default); ``model``: the NGSIM drivers' Style BC (the on-ramp; else the built-in
    styles'), ``profiles``: their calibrated profiles.xml, ``styles_model``: a model of the built-in
    styles (the city grid; trained here when not given)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if styles_model is None:
        _, styles_model = model_on_builtin_styles(out)
    results = {"city": city(out, styles_model, trips=trips, seed=seed)}
    done = {seed: {"idm_bare_sumo": results["city"]["idm_bare_sumo"], "learned": results["city"]["after"]}}  # the default, run above
    results["city_seeds"] = city_seeds(out, styles_model, trips=trips, seeds=city_seed_list, known=done)
    results["on_ramp"] = on_ramp(out, model or styles_model, profiles=profiles,
                                 reference_speed=NGSIM_REFERENCE_SPEED if model is not None else 30.0, seed=seed)
    (out / "cooperation.json").write_text(json.dumps(results, indent=2))
    return results


def _line(name: str, r: dict) -> str:
    return (f"{name}: {r.get('inserted', r['trips'])} inserted, {r.get('arrived', r['trips'])} arrived, {r['teleports']} teleports, "
            f"{r['collisions']} collisions, {r['emergency_braking_warnings']} emergency-braking warnings"
            + (f", {r['lane_change_yield_steps']} of {r['learned_vehicle_steps']} learned vehicle-steps yielding" if "learned_vehicle_steps" in r else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--model", type=Path, help="the NGSIM drivers' Style BC model (the on-ramp)")
    ap.add_argument("--profiles", type=Path, help="their calibrated profiles.xml (the on-ramp's IDM reference)")
    ap.add_argument("--styles-model", type=Path, help="a model of the built-in styles (the city grid)")
    ap.add_argument("--trips", type=int, default=800)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    t0 = time.perf_counter()
    results = run(args.out, model=args.model, profiles=args.profiles, styles_model=args.styles_model, trips=args.trips, seed=args.seed)
    for part, r in results.items():
        if part == "city_seeds":
            for side, name in (("idm_bare_sumo", "IDM, bare sumo"), ("learned", "all learned (default)")):
                print(f"city, seeds {r['seeds']}: " + _line(name, r["total"][side]) + (f" → {'PASS' if r['checks_pass'] else 'FAIL'}" if side == "learned" else ""))
            continue
        print(f"{part}: " + _line("IDM, bare sumo", r["idm_bare_sumo"]))
        for when in ("before", "after"):
            print(f"{part}: " + _line(f"all learned, {when} the fix", r[when]) + f" → {'PASS' if r[when]['checks_pass'] else 'FAIL'}")
    print(f"wrote {args.out / 'cooperation.json'} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
