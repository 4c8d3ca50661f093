"""Traffic, not one follower: the classic experiments with learned drivers (issue 19 §2, §3, §5).

    nice -n 10 python benchmarks/traffic.py --out bench-traffic
    nice -n 10 python benchmarks/traffic.py --out bench-traffic --model M.pt --profiles P.json   # other drivers

One run (the README's Traffic table is its output):

1. The default ``train`` of the shared NGSIM drivers (learned), their calibrated profiles (IDM, in
   the bare ``sumo``) and SUMO's default car, side by side (``driverstyle traffic ... --experiment
   all``):
   - ring at Sugiyama's setting (22 cars, 230 m, 11.11 m/s, one car stops 3 s): wave speed of the
     learned drivers in −25…−15 km/h, a jam forms (speed spread against IDM's), 0 collisions;
   - bottleneck: 0 collisions, emergency-braking warnings ≤ the calibrated IDM run's, discharge
     flow beside IDM's and the 2,000 veh/h/lane reference;
   - fd: capacity and congested wave speed for learned, IDM and SUMO default;
   - platoon: speed std by position and its growth.
2. The built-in styles (``generate`` + ``train``, small, as benchmarks/simulate.py makes them):
   - dense styles: in the platoon at three head speeds (free = the limit, 20, 10 m/s) the styles
     keep the order of their demonstrations' time headway (aggressive T 0.6 s below conservative
     and keep_speed, 1.5 s);
   - ring flow per style at one density (40 veh/km/lane, a 500 m ring at 30 m/s): aggressive above
     conservative; free flow (10 veh/km/lane): keep_speed the lowest.
3. docs/traffic_ring.png: the ring's time-space diagrams, learned | IDM | SUMO default.

4. platoon replay of the shared NGSIM chains (benchmarks/platoon_replay.py: learned vs calibrated
   IDM per chain position, trained on the first 70 % of every pair, chains replayed over the last 30 %);
5. cooperation (benchmarks/traffic_cooperation.py): the city grid with lane changes at junctions,
   all learned (teleports, arrivals), and the on-ramp's emergency braking against IDM.

Without ``--model``/``--profiles`` (and no shared artefacts) the model is the default ``train`` of
the NGSIM file in data/ and the profiles its default ``calibrate``, made here once into OUT.
The machine is shared: wall times are noisy, figures are not (every run is seeded).
"""

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from driverstyle.traffic import TrafficSettings, run_traffic  # noqa: E402

#: Where a developer's machine keeps the shared model and profiles (DRIVERSTYLE_ARTIFACTS; absent: made here).
ARTIFACTS = Path(os.environ.get("DRIVERSTYLE_ARTIFACTS", "/work/artifacts"))
NGSIM = HERE.parent / "data" / "ngsim_i80_0400_0415_pairs.parquet"


def ngsim_drivers(out: Path, model: str | None, profiles: str | None, *, need: tuple[str, ...] = ("model", "profiles")) -> tuple[Path, Path]:
    """The learned model and calibrated profiles of the NGSIM drivers: as given, else the shared
    artefacts, else the default ``train``/``calibrate`` of data/'s NGSIM file, made into ``out``
    once (only those in ``need``)."""
    from driverstyle.calibrate import calibrate, write_profiles
    from driverstyle.importers import import_ngsim
    from driverstyle.learn.model import save
    from driverstyle.learn.recipe import learn

    model_path = Path(model) if model else (ARTIFACTS / "ngsim_model.pt" if (ARTIFACTS / "ngsim_model.pt").is_file() else out / "ngsim_model.pt")
    profiles_path = Path(profiles) if profiles else (ARTIFACTS / "ngsim_profiles.json" if (ARTIFACTS / "ngsim_profiles.json").is_file() else out / "ngsim_profiles.json")
    make_model, make_profiles = "model" in need and not model_path.is_file(), "profiles" in need and not profiles_path.is_file()
    if make_model or make_profiles:
        table = import_ngsim(NGSIM).table
        if make_model:
            save(learn(table, progress=False), model_path)
        if make_profiles:
            write_profiles(calibrate(table, progress=False), profiles_path.with_suffix(".xml"))
    return model_path, profiles_path


def _fmt(v, digits=1):
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


#: The benchmark's settings: the defaults of ``driverstyle traffic`` but shorter runs where the
#: figure is an average (the machine is shared): 8 fd densities of 240 s, a 420 s bottleneck demand.
SETTINGS = TrafficSettings(fd_densities=(10, 20, 30, 40, 60, 80, 100, 120), fd_duration=240.0, bottleneck_demand=420.0,
                           bottleneck_end=720.0, dense_duration=150.0)


def ngsim_part(drivers: Path, out: Path, seed: int, *, sumo_default: bool, experiments: tuple[str, ...]) -> dict:
    """``driverstyle traffic`` for ``drivers`` (the model: learned, with SUMO's default car; or
    the profiles: calibrated IDM), every experiment. The two run apart (the model's and the
    profiles' artefacts are ready at different times) and are merged column by column."""
    t0 = time.perf_counter()
    result = run_traffic(drivers, out, experiments=experiments, seed=seed, settings=SETTINGS,
                         sumo_default=sumo_default,
                         table=ARTIFACTS / "ngsim.parquet" if (ARTIFACTS / "ngsim.parquet").is_file() else None)
    result["wall_seconds"] = time.perf_counter() - t0
    return result


def merge(parts: list[dict]) -> dict:
    """One traffic result with the columns learned, idm, sumo from the parts' runs (a part: some
    columns, some experiments)."""
    merged = {"columns": {}, "experiments": {}, "wall_seconds": 0.0}
    for part in parts:
        merged["columns"].update(part["columns"])
        merged["wall_seconds"] += part["wall_seconds"]
        for name, figures in part["experiments"].items():
            into = merged["experiments"].setdefault(name, {})
            for key, value in figures.items():
                if key == "dense_styles":
                    into.setdefault(key, {}).update(value)
                elif key in part["columns"] or key not in into:
                    into[key] = value
    merged["columns"] = {k: merged["columns"][k] for k in ("learned", "idm", "sumo") if k in merged["columns"]}
    return merged


def styles_part(out: Path, seed: int) -> dict:
    from simulate import model_on_builtin_styles

    _, model = model_on_builtin_styles(out)  # out/styles.parquet, out/model.pt (kept: a rerun reuses them)
    t0 = time.perf_counter()
    dense = run_traffic(model, out / "styles-platoon", experiments=("platoon",), seed=seed, sumo_default=False, settings=SETTINGS)
    per_style = {}
    for style in ("aggressive", "conservative", "keep_speed"):
        r = run_traffic(model, out / f"styles-fd-{style}", experiments=("fd",), drivers=f"style:{style}", seed=seed, sumo_default=False,
                        settings=TrafficSettings(fd_densities=(10.0, 40.0), fd_duration=SETTINGS.fd_duration))
        points = {p["density_veh_km"]: p for p in r["experiments"]["fd"]["learned"]["points"]}
        per_style[style] = {"free_flow_veh_h": points[10.0]["flow_veh_h"], "free_speed": points[10.0]["mean_speed"],
                            "flow_40_veh_h": points[40.0]["flow_veh_h"], "speed_40": points[40.0]["mean_speed"],
                            "collisions": r["experiments"]["fd"]["learned"]["collisions"]}
    return {"model": str(model), "dense": dense["experiments"]["platoon"].get("dense_styles", {}).get("learned", {}),
            "per_style": per_style, "wall_seconds": time.perf_counter() - t0}


def report(ngsim: dict, styles: dict) -> tuple[str, dict]:
    e = ngsim["experiments"]
    cols = list(ngsim["columns"])
    ring, bott, fd, pl = e["ring"], e["bottleneck"], e["fd"], e["platoon"]
    lines = ["| experiment | figure | " + " | ".join(cols) + " | reference |", "|---|---|" + "---|" * len(cols) + "---|"]

    def row(exp, label, block, key, ref="", digits=1):
        lines.append(f"| {exp} | {label} | " + " | ".join(_fmt((block.get(c) or {}).get(key), digits) for c in cols) + f" | {ref} |")

    row("ring", "wave speed (km/h)", ring, "wave_speed_kmh", "≈ −20 (Sugiyama 2008); target −25…−15")
    row("ring", "speed spread across cars (m/s)", ring, "speed_spread", "", 2)
    row("ring", "stopped car-samples (share)", ring, "stopped_share", "cars stop", 3)
    row("ring", "lowest speed (m/s)", ring, "min_speed", "0", 2)
    row("ring", "minimum gap (m)", ring, "min_gap", "", 2)
    row("ring", "collisions", ring, "collisions", "0")
    row("platoon", "speed std, 1st follower (m/s)", pl, "first_follower_speed_std", "", 2)
    row("platoon", "speed std, 25th follower (m/s)", pl, "last_speed_std", "", 2)
    row("platoon", "growth last/first", pl, "growth_last_over_first", "grows (Jiang 2014)", 2)
    row("platoon", "concave growth", pl, "concave", "yes (Jiang 2014)")
    row("bottleneck", "discharge flow (veh/h/lane)", bott, "discharge_flow_veh_h_lane", "≈ 2,000 (I-80)", 0)
    row("bottleneck", "queue, longest (m)", bott, "queue_max_m", "", 0)
    row("bottleneck", "travel time, mean (s)", bott, "travel_time_mean_s", "")
    row("bottleneck", "emergency-braking warnings", bott, "emergency_braking_warnings", "≤ IDM's")
    row("bottleneck", "collisions", bott, "collisions", "0")
    row("bottleneck", "teleports", bott, "teleports", "0")
    row("fd", "capacity (veh/h/lane)", fd, "capacity_veh_h_lane", "≈ 2,000", 0)
    row("fd", "critical density (veh/km/lane)", fd, "critical_density_veh_km", "")
    row("fd", "congested wave speed (km/h)", fd, "congested_wave_speed_kmh", "−15 ± 5 (Treiber & Kesting)")
    row("fd", "collisions", fd, "collisions", "0")
    if "table" in fd:
        lines.append(f"| fd | recorded NGSIM rows: median density / flow | {_fmt(fd['table']['density_veh_km_median'])} veh/km, "
                     f"{_fmt(fd['table']['flow_veh_h_median'], 0)} veh/h | | | |")

    from driverstyle.traffic import dense_order

    lines += ["", "| built-in styles | head | aggressive | conservative | keep_speed | order of T kept |", "|---|---|---|---|---|---|"]
    for head, d in styles["dense"].items():
        d.update(dense_order(d["styles"]))  # with this checkout's rule
        s = d["styles"]
        lines.append(f"| dense: time headway (s) @ speed (m/s), gap (m) | {head} | " + " | ".join(
            f"{_fmt(s[k]['time_headway'], 2)} @ {_fmt(s[k]['speed'])}, {_fmt(s[k]['gap'])}" if k in s else "—"
            for k in ("aggressive", "conservative", "keep_speed")) + f" | {_fmt(d['order_kept'])} |")
    ps = styles["per_style"]
    lines.append("| ring flow at 40 veh/km/lane (veh/h) | 30 m/s limit | " + " | ".join(_fmt(ps[k]["flow_40_veh_h"], 0) for k in ps) + " | |")
    lines.append("| free flow at 10 veh/km/lane (veh/h) | 30 m/s limit | " + " | ".join(_fmt(ps[k]["free_flow_veh_h"], 0) for k in ps) + " | |")

    learned, idm = ring.get("learned", {}), ring.get("idm", {})
    checks = {
        "ring wave speed of learned in -25..-15 km/h": learned.get("wave_speed_kmh") is not None and -25 <= learned["wave_speed_kmh"] <= -15,
        # The test of a jam: a wave the field shows, and the spread across cars reported
        # against IDM's. Whether cars stop outright (Sugiyama's drivers do) is the row above.
        "ring: a jam forms for learned (a wave, speed spread above IDM's)": bool(learned.get("wave")) and (
            learned.get("speed_spread") or 0) > (idm.get("speed_spread") if idm.get("speed_spread") is not None else float("inf")),
        "ring: 0 collisions (learned)": learned.get("collisions") == 0,
        "bottleneck: 0 collisions (learned)": bott.get("learned", {}).get("collisions") == 0,
        "bottleneck: emergency braking learned <= IDM": (bott.get("learned", {}).get("emergency_braking_warnings", 1e9)
                                                         <= bott.get("idm", {}).get("emergency_braking_warnings", -1)),
        "ring, bottleneck: 0 teleports (learned)": all((e[x].get("learned") or {}).get("teleports", 0) == 0 for x in ("ring", "bottleneck")),
        "dense styles: order kept at every head speed": bool(styles["dense"]) and all(d["order_kept"] for d in styles["dense"].values()),
        "styles: aggressive ring flow > conservative at 40 veh/km": ps["aggressive"]["flow_40_veh_h"] > ps["conservative"]["flow_40_veh_h"],
        "styles: keep_speed lowest free flow": ps["keep_speed"]["free_flow_veh_h"] < min(ps["aggressive"]["free_flow_veh_h"], ps["conservative"]["free_flow_veh_h"]),
    }
    lines += ["", "| check | result |", "|---|---|"] + [f"| {k} | {'PASS' if v else 'MISS'} |" for k, v in checks.items()]
    lines.append(f"\nspeed spread on the ring: learned {_fmt(learned.get('speed_spread'), 2)} m/s against IDM {_fmt(idm.get('speed_spread'), 2)} m/s")
    return "\n".join(lines), checks


def ring_pngs(out: Path, parts: list[dict], docs: Path) -> None:
    """docs/traffic_ring.png: the ring's time-space diagrams learned | IDM | SUMO default, side by
    side (the two runs' PNGs joined)."""
    from driverstyle.report.figures import FIG_DPI, _pyplot, save

    plt = _pyplot()
    rings = sorted((list(p["columns"]) != ["learned", "sumo"], p["folder"]) for p in parts if "ring" in p["experiments"])
    if len(rings) == 1:
        shutil.copyfile(out / rings[0][1] / "ring_time_space.png", docs)
        return
    images = [plt.imread(out / folder / "ring_time_space.png") for _, folder in rings]
    fig, axes = plt.subplots(1, 2, figsize=(16.0, 4.5), dpi=FIG_DPI, gridspec_kw={"width_ratios": [i.shape[1] for i in images]})
    for ax, image in zip(axes, images):
        ax.imshow(image)
        ax.axis("off")
    fig.tight_layout()
    save(fig, docs)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="working folder (traffic outputs, traffic-benchmark.json)")
    parser.add_argument("--model", default=None, help="learned NGSIM drivers (default: the shared artefact, else trained here)")
    parser.add_argument("--profiles", default=None, help="their calibrated profiles.json (default: the shared artefact, else calibrated here)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--docs", default=str(HERE.parent / "docs" / "traffic_ring.png"), help="where the README's ring PNG goes")
    parser.add_argument("--part", choices=("all", "ngsim-learned", "ngsim-idm", "styles", "platoon-replay", "cooperation", "table"), default="all",
                        help="run one part only (its result is kept in OUT/<part>-<experiments>.json; the table needs all); table: only the table")
    parser.add_argument("--experiment", default=None, help="ngsim parts: these experiments only (comma-separated; default: all four)")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    experiments = tuple(args.experiment.split(",")) if args.experiment else ("ring", "platoon", "bottleneck", "fd")
    need = {"all": ("model", "profiles"), "cooperation": ("model", "profiles"), "ngsim-learned": ("model",), "ngsim-idm": ("profiles",)}.get(args.part, ())
    model, profiles = ngsim_drivers(out, args.model, args.profiles, need=need) if need else (None, None)
    if args.part in ("all", "platoon-replay"):
        import platoon_replay

        first70 = {k: ARTIFACTS / f"ngsim_first70_{name}" for k, name in (("model", "model.pt"), ("profiles", "profiles.json"))}
        # The shared first-70 % artefacts when there are, else trained and calibrated there.
        result = platoon_replay.run(**{k: (p if p.is_file() else None) for k, p in first70.items()})
        (out / "platoon-replay.json").write_text(json.dumps(result, indent=2, default=str))
        print(json.dumps(result, indent=2, default=str), flush=True)
    if args.part in ("all", "cooperation"):
        import traffic_cooperation

        result = traffic_cooperation.run(out / "cooperation", model=model, profiles=profiles.with_suffix(".xml"))
        (out / "cooperation.json").write_text(json.dumps(result, indent=2, default=str))
        print(json.dumps(result, indent=2, default=str), flush=True)
    for part, drivers, sumo in (("ngsim-learned", model, True), ("ngsim-idm", profiles, False)):
        if args.part in ("all", part):
            name = f"{part}-{'-'.join(experiments)}"
            shutil.rmtree(out / name, ignore_errors=True)
            result = ngsim_part(Path(drivers), out / name, args.seed, sumo_default=sumo, experiments=experiments)
            result["folder"] = name
            (out / f"{name}.json").write_text(json.dumps(result, indent=2))
            print(f"{name}: {result['wall_seconds']:.0f} s", flush=True)
    if args.part in ("all", "styles"):
        for stale in ("styles-platoon", "styles-fd-aggressive", "styles-fd-conservative", "styles-fd-keep_speed"):
            shutil.rmtree(out / stale, ignore_errors=True)
        styles = styles_part(out, args.seed)
        (out / "styles.json").write_text(json.dumps(styles, indent=2))
        print(f"styles part: {styles['wall_seconds']:.0f} s", flush=True)
    parts = [json.loads(f.read_text()) for f in sorted(out.glob("ngsim-*.json"))]
    found = {(c, e) for p in parts for c in p["columns"] for e in p["experiments"]}
    wanted = {(c, e) for c in ("learned", "idm", "sumo") for e in ("ring", "platoon", "bottleneck", "fd")}
    missing = sorted(wanted - found)
    if not (out / "styles.json").is_file() or any(c != "idm" for c, _ in missing):
        print(f"not yet complete: missing {missing}{'' if (out / 'styles.json').is_file() else ' and the styles part'}")
        return 0
    if missing:  # the table goes out without the calibrated IDM column, and says so
        print(f"WARNING: no calibrated IDM figures for {', '.join(e for _, e in missing)} (run --part ngsim-idm once the profiles exist)")
    ngsim = merge(parts)
    styles = json.loads((out / "styles.json").read_text())
    text, checks = report(ngsim, styles)
    ring_pngs(out, parts, Path(args.docs))
    (out / "traffic-benchmark.json").write_text(json.dumps({"ngsim": ngsim, "styles": styles, "checks": checks}, indent=2))
    (out / "traffic-table.txt").write_text(text + "\n")  # the README table, markdown
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
