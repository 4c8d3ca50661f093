"""The report's data stage: read the inputs, drive SUMO or replay the leaders, train the BC
baseline, compute every table and draw the figures (:mod:`driverstyle.report.figures`).

:func:`compute_report` returns the report.json dict; :mod:`driverstyle.report.page` renders it.
A section is a dict ``{"id", "title", "blocks"}``; a block is a table (``columns``, ``rows``), a
figure (``file`` beside the page, ``caption``), a text or a warning.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import warnings
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pandas as pd

from driverstyle.report import figures
from driverstyle.table import file_sha256
from driverstyle.types import DriverstyleError

STAT_COLUMNS = ("episodes", "avg_speed", "mean_gap", "total_distance", "collisions")
STAT_HEADERS = ("episodes", "avg speed (m/s)", "mean gap (m)", "total distance (m)", "collisions")
#: The lane-change block (tables with the lane-change columns): keys of metrics.group_stats.
LANE_CHANGE_STAT_KEYS = ("lane_changes", "lane_changes_per_km", "lead_gap_median", "lead_gap_mean", "lag_gap_median",
                         "lag_gap_mean", "right_lane_share")
LANE_CHANGE_HEADERS = ("lane changes", "per km", "lead gap, median (m)", "lead gap, mean (m)", "lag gap, median (m)",
                       "lag gap, mean (m)", "share in the right lane")
IDM_KEYS = ("accel", "decel", "tau", "min_gap", "desired_speed", "delta")
IDM_HEADERS = ("a (m/s²)", "b (m/s²)", "T (s)", "s0 (m)", "v0 (m/s)", "δ")
REPLAY_DRIVERS = 3  # drivers whose observed and simulated spacing are plotted
#: A table whose every row has this ``source`` came from SUMO's car_following (generate, drive):
#: its drivers are reproduced by free driving there; any other table by leader replay.
FREE_DRIVING_SOURCE = "sumo"
#: How far the rollout seed may be moved up to find episodes no training episode used.
MAX_SEED_SHIFT = 1000
ALGO_LABELS = {"stylebc": "Style BC", "bc": "BC", "gail": "GAIL", "infogail": "InfoGAIL"}


class ReportInputError(DriverstyleError):
    """An input of the report is missing or is not what it should be."""


class ReportWarning(UserWarning):
    """The report was written, but one of its inputs deserves a look (it is on the page too)."""


# --------------------------------------------------------------------------------------------
# Blocks
# --------------------------------------------------------------------------------------------


def clean(value):
    """JSON-safe copy: numpy scalars to Python, NaN/inf to None."""
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(float(value)) else None
    return value


def _table(title: str, columns: list[str], rows: list[list]) -> dict:
    return {"type": "table", "title": title, "columns": list(columns), "rows": clean(rows)}


def _figure(file: str, caption: str) -> dict:
    return {"type": "figure", "file": file, "caption": caption}


def _text(text: str) -> dict:
    return {"type": "text", "text": text}


def _warning(text: str) -> dict:
    return {"type": "warning", "text": text}


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------


def need_file(path: Path, what: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise ReportInputError(f"{path}: no such {what} file")
    return path


def load_model(path: Path, what: str):
    from driverstyle.learn.model import load

    return load(need_file(path, what))


def _command_output(folder: Path, name: str, command: str, check) -> tuple[Path, object]:
    """``name`` (a JSON file) in the output folder of ``driverstyle <command>`` (or the file
    itself), read and checked by ``check`` (raising KeyError/TypeError/ValueError on a bad file)."""
    folder = Path(folder)
    path = folder / name if folder.is_dir() else folder
    if not path.is_file():
        raise ReportInputError(f"{folder}: no {name} there (give the folder written by driverstyle {command})")
    try:
        content = json.loads(path.read_text())
        check(content)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ReportInputError(f"{path}: not a driverstyle {name} ({type(exc).__name__}: {exc})") from None
    return path, content


def load_crosscheck(folder: Path) -> tuple[Path, list[dict]]:
    def check(rows):
        for r in rows:
            r["driver_id"], r["sumo"]["avg_speed"], r["highway_env"]["avg_speed"], r["replay_gap_rmse"]  # noqa: B018

    return _command_output(folder, "crosscheck.json", "crosscheck", check)


def load_profile_rows(path: Path) -> list[dict]:
    path = need_file(path, "profiles")
    try:
        rows = json.loads(path.read_text())
        for r in rows:
            str(r["driver_id"]), [float(r[k]) for k in IDM_KEYS]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ReportInputError(f"{path}: not a driverstyle profiles.json ({type(exc).__name__}: {exc})") from None
    return rows


def training_check(table: pd.DataFrame, model, demos: Path, model_path: Path) -> dict:
    """Whether ``table`` is the one ``model`` learned from, by content hash, and the warning if not."""
    from driverstyle.table import table_sha256

    digest = table_sha256(table)
    known = model.table_sha256
    same = None if known is None else digest == known
    warning = None
    if same is False:
        warning = (f"{demos} is not the table {model_path} was trained on (content sha256 {digest[:12]}…, the model's "
                   f"{known[:12]}…): the Data section describes other demonstrations than the model's, and the "
                   "Reproduction cannot tell which of its episodes the model saw")
    elif same is None:
        warning = (f"{model_path} records no training-table hash (written by an older driverstyle): whether {demos} "
                   "is its training table cannot be checked")
    return {"demos_sha256": digest, "model_table_sha256": known, "demos_is_training_table": same, "warning": warning}


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------


def _stat_rows(rows: list[dict], *prefix) -> list[list]:
    return [[*prefix, r["group"], *(r[k] for k in STAT_COLUMNS)] for r in rows]


def _episode_durations(table: pd.DataFrame) -> pd.Series:
    """Duration of each episode, s: its rows × dt."""
    from driverstyle.metrics import episode_stats

    eps = episode_stats(table)
    return eps["rows"] * eps["dt"]


def _has_style(table: pd.DataFrame) -> bool:
    return "style" in table.columns and bool(table["style"].notna().any()) and bool((table["style"].astype(str) != "").any())


def _data_section(table: pd.DataFrame, warning: str | None) -> dict:
    from driverstyle.metrics import group_stats

    durations = _episode_durations(table)
    has_style = _has_style(table)
    sources = sorted(table["source"].dropna().astype(str).unique()) if "source" in table.columns else []
    facts = [
        ["drivers", int(table["driver_id"].nunique())],
        ["styles", int(table["style"].nunique()) if has_style else None],
        ["episodes", int(table["episode_id"].nunique())],
        ["rows", int(len(table))],
        ["episode duration, min (s)", float(durations.min())],
        ["episode duration, median (s)", float(durations.median())],
        ["episode duration, max (s)", float(durations.max())],
        ["total duration (s)", float(durations.sum())],
        ["sources", ", ".join(sources) if sources else None],
    ]
    blocks = [_warning(warning)] if warning else []
    blocks.append(_table("Demonstrations", ["quantity", "value"], facts))
    by_style = group_stats(table, by="style") if has_style else []
    by_driver = group_stats(table, by="driver")
    if has_style:
        blocks.append(_table("Per style (Table 2)", ["style", *STAT_HEADERS], _stat_rows(by_style)))
    blocks.append(_table("Per driver", ["driver", *STAT_HEADERS], _stat_rows(by_driver)))
    if "lane_changes_per_km" in by_driver[0]:  # the table has the lane-change columns (metrics.group_stats)
        for title, what, rows in (("Lane changes per style", "style", by_style), ("Lane changes per driver", "driver", by_driver)):
            if rows:
                blocks.append(_table(title, [what, *LANE_CHANGE_HEADERS], [[r["group"], *(r[k] for k in LANE_CHANGE_STAT_KEYS)] for r in rows]))
    return {"id": "data", "title": "Data", "blocks": blocks}


# --------------------------------------------------------------------------------------------
# Reproduction
# --------------------------------------------------------------------------------------------


def _rel(value, reference):
    if value is None or reference is None or reference == 0 or not np.isfinite(reference):
        return None
    return 100.0 * (value - reference) / abs(reference)


def _comparison_rows(stats: dict[str, list[dict]], reference: str) -> list[list]:
    """One row per (group, source): the stats and the relative errors (%) against ``reference``."""
    ref = {r["group"]: r for r in stats[reference]}
    rows = []
    for group in sorted(ref):
        for source, groups in stats.items():
            r = next((g for g in groups if g["group"] == group), None)
            if r is None:
                continue
            errs = [None if source == reference else _rel(r[k], ref[group][k]) for k in ("avg_speed", "mean_gap", "total_distance")]
            rows.append([group, source, *(r[k] for k in STAT_COLUMNS), *errs])
    return rows


def _time_series(rows: pd.DataFrame) -> pd.DataFrame:
    """Mean over episodes, per time since the episode's start (s): speed, gap, distance."""
    t0 = rows.groupby("episode_id")["t"].transform("min")
    p0 = rows.groupby("episode_id")["position"].transform("min")
    frame = pd.DataFrame({"t": (rows["t"] - t0).round(6), "speed": rows["speed"], "gap": rows["gap"],
                          "distance": rows["position"] - p0})
    return frame.groupby("t", sort=True).mean()


def is_free_driving(table: pd.DataFrame) -> bool:
    """Whether the table came from SUMO's car_following (every row's ``source`` is ``sumo``), so
    that its drivers can be driven there; NGSIM, FCD and other recordings are not."""
    return "source" in table.columns and bool(table["source"].astype(str).eq(FREE_DRIVING_SOURCE).all())


def _episode_seeds(model, sc, *, episodes: int, duration: float, seed: int) -> dict[str, list[int]]:
    """The SUMO seed of every episode ``drive(model, all_drivers=True, seed=seed)`` runs, per driver."""
    from driverstyle.drive import rollout_episodes

    seeds: dict[str, list[int]] = {}
    for driver_id, _, ep_seed, _, _ in rollout_episodes(model, list(model.driver_ids), sc, episodes=episodes, duration=duration, seed=seed):
        seeds.setdefault(driver_id, []).append(int(ep_seed))
    return seeds


def out_of_sample_seed(models: list, *, episodes: int, duration: float, seed: int, training_seeds: set[int]) -> tuple[int, dict[str, list[int]]]:
    """The first rollout seed from ``seed`` up whose episodes (for every model in ``models``) use
    none of ``training_seeds``, and the first model's episode seeds per driver under it."""
    from driverstyle.drive import checked_scenario
    from driverstyle.scenario import DEFAULT_SCENARIO

    sc, duration = checked_scenario(models[0], DEFAULT_SCENARIO, duration, episodes, 1)
    for base in range(seed, seed + MAX_SEED_SHIFT + 1):
        per_model = [_episode_seeds(m, sc, episodes=episodes, duration=duration, seed=base) for m in models]
        if not training_seeds.intersection(s for seeds in per_model for values in seeds.values() for s in values):
            return base, per_model[0]
    raise ReportInputError(f"no rollout seed in {seed}..{seed + MAX_SEED_SHIFT} avoids the training table's seeds")


def _free_driving_sections(model, bc, table: pd.DataFrame, out: Path, *, seed: int, episodes: int, check: dict) -> tuple[list[dict], dict]:
    from driverstyle.drive import drive, drive_experts
    from driverstyle.metrics import group_stats

    duration = float(round(_episode_durations(table).median(), 6))
    drivers = list(model.driver_ids)
    with_experts = bool(drivers) and all(d in model.idm_params for d in drivers)
    label = ALGO_LABELS.get(model.algo, model.algo)
    has_seeds = "seed" in table.columns and check["demos_is_training_table"] is not False
    training_seeds = {int(s) for s in pd.to_numeric(table["seed"], errors="coerce").dropna()} if has_seeds else set()
    try:
        rollout_seed, episode_seeds = out_of_sample_seed([model] if bc is None else [model, bc], episodes=episodes, duration=duration,
                                                         seed=seed, training_seeds=training_seeds)
        rollouts = {}
        if with_experts:
            rollouts["expert"] = drive_experts(model, drivers, episodes=episodes, duration=duration, seed=rollout_seed)
        rollouts[label] = drive(model, all_drivers=True, episodes=episodes, duration=duration, seed=rollout_seed, progress=False)
        if bc is not None:
            rollouts["BC"] = drive(bc, all_drivers=True, episodes=episodes, duration=duration, seed=rollout_seed, progress=False)
    except DriverstyleError as exc:
        return [{"id": "reproduction", "title": "Reproduction", "blocks": [_text(f"The model could not be driven in SUMO: {exc}")]}], {"mode": "free driving", "error": str(exc)}
    used = sorted({s for values in episode_seeds.values() for s in values})
    summary = {"mode": "free driving", "scenario": "car_following", "requested_seed": int(seed), "rollout_seed": int(rollout_seed),
               "episode_seeds": episode_seeds, "training_seeds": len(training_seeds) if has_seeds else None,
               "out_of_sample": (not training_seeds.intersection(used)) if has_seeds else None}
    tables = {name: r.table for name, r in rollouts.items()}
    reference = "expert"
    if not with_experts:
        reference = "demonstrations"
        tables = {"demonstrations": table, **tables}
    facts = [
        ["rollout episodes per driver", int(episodes)],
        ["rollout duration (s)", duration],
        ["rollout seed", int(rollout_seed)],
        ["rollout seed asked for", int(seed)],
        ["distinct episode seeds", len(used)],
        ["training episode seeds", len(training_seeds) if has_seeds else None],
        ["episode seeds shared with training", len(training_seeds.intersection(used)) if has_seeds else None],
        *[[f"collisions, {name}", int(r.collisions)] for name, r in rollouts.items()],
    ]
    if has_seeds:
        sample = (f"Out of sample: the {len(used)} rollout episodes draw traffic that no training episode saw; none of their "
                  f"SUMO seeds is among the {len(training_seeds)} seeds of the training table's episodes (its seed column)")
        sample += "." if rollout_seed == seed else f"; seed {seed} would have reused some, so the rollouts use seed {rollout_seed}."
    else:
        sample = ("The demonstrations record no episode seeds (no seed column, or not the model's training table): "
                  "whether the rollouts' traffic differs from the training episodes' cannot be checked.")
    headers = ["source", *STAT_HEADERS, "avg speed err (%)", "mean gap err (%)", "distance err (%)"]
    note = ("Experts: SUMO's IDM with each driver's true parameters, on the same seeds as the learned drivers. "
            if with_experts else "The model knows no true IDM parameters: errors are against the demonstrations (other traffic). ")
    note += ("BC: plain behaviour cloning, no style input. " if bc is not None else "No BC baseline. ")
    note += "Relative errors are (learned − reference) / reference."
    blocks = [_text("Free driving in SUMO's car_following scenario. " + sample),
              _text(note), _table("Rollouts", ["quantity", "value"], facts),
              _table("Rollout episode seeds", ["driver", "SUMO seeds"], [[d, ", ".join(map(str, s))] for d, s in episode_seeds.items()])]
    has_style = _has_style(table)
    if has_style:
        per_style = {name: group_stats(t[t["style"].astype(str) != ""], by="style") for name, t in tables.items()}
        blocks.append(_table("Per style", ["style", *headers], _comparison_rows(per_style, reference)))
    per_driver = {name: group_stats(t, by="driver") for name, t in tables.items()}
    blocks.append(_table("Per driver", ["driver", *headers], _comparison_rows(per_driver, reference)))
    sections = [{"id": "reproduction", "title": "Reproduction", "blocks": blocks}]

    if has_style:
        figs = []
        styles = sorted({s for s in table["style"].dropna().astype(str) if s})
        for i, style in enumerate(styles):
            name = f"fig_timeseries_{i:02d}.png"
            figures.time_series(style, {src: _time_series(t[t["style"].astype(str) == style]) for src, t in tables.items()}, out / name)
            figs.append(_figure(name, f"{style}: speed, gap and distance against time, {reference} and cloned drivers"))
        sections.append({"id": "timeseries", "title": "Time series per style", "blocks": figs})
    return sections, summary


def _first_segments(replayed: dict[str, pd.DataFrame], drivers: list[str]) -> list[tuple[str, pd.DataFrame, dict[str, pd.DataFrame]]]:
    """Figure panels: each driver's first replayed segment, observed and under every model."""
    panels = []
    for d in drivers:
        simulated, observed = {}, None
        for label, rows in replayed.items():
            mine = rows[rows["driver_id"] == d]
            if len(mine):
                seg = mine[mine["segment"] == mine["segment"].iloc[0]]
                simulated[label] = seg[["t", "gap"]]
                observed = seg[["t", "obs_gap"]].rename(columns={"obs_gap": "gap"}) if observed is None else observed
        if observed is not None:
            panels.append((d, observed, simulated))
    return panels


def _replay_sections(model, bc, table: pd.DataFrame, out: Path) -> tuple[list[dict], dict]:
    from driverstyle.replay import leader_replay, replay_metrics

    models = {ALGO_LABELS.get(model.algo, model.algo): model, **({"BC": bc} if bc is not None else {})}
    try:
        replayed = {label: leader_replay(table, model=m, progress=False) for label, m in models.items()}
    except DriverstyleError as exc:
        return [{"id": "reproduction", "title": "Reproduction", "blocks": [_text(f"No leader replay of the demonstrations: {exc}")]}], {"mode": "leader replay", "error": str(exc)}
    sources = sorted(table["source"].dropna().astype(str).unique()) if "source" in table.columns else []
    note = (f"The demonstrations ({', '.join(sources) or 'no source column'}) were not recorded in driverstyle's SUMO scenario, so "
            "their drivers are reproduced by leader replay, not by free driving: for every stretch of an episode behind one "
            "leader (5 s or more), the leader replays its recorded speeds in SUMO and the follower, from the recorded speed "
            "and gap, is driven by the learned policy (with the driver's own style vector where the model has them). "
            "The reference is the recorded follower. "
            "The stretches are the training demonstrations themselves, driven in closed loop (the model learned one-step "
            "accelerations from them). Relative errors are (simulated − observed) / observed.")
    summary_rows, driver_rows = [], []
    for label, rows in replayed.items():
        metrics = replay_metrics(rows)
        means = rows.groupby("driver_id", sort=True)[["speed", "obs_speed", "gap", "obs_gap"]].mean()
        summary_rows.append([label, len(metrics), int(metrics["segments"].sum()), int(len(rows)),
                             float(metrics["spacing_rmse"].median()), float(metrics["spacing_rmse"].mean()),
                             float(metrics["spacing_nrmse"].median()), float(metrics["speed_rmse"].median()),
                             _rel(float(rows["speed"].mean()), float(rows["obs_speed"].mean())),
                             _rel(float(rows["gap"].mean()), float(rows["obs_gap"].mean())), int(metrics["collisions"].sum())])
        for d, m in metrics.iterrows():
            mean = means.loc[d]
            driver_rows.append([d, label, int(m["segments"]), m["spacing_rmse"], m["spacing_nrmse"], m["speed_rmse"],
                                mean["speed"], mean["obs_speed"], _rel(mean["speed"], mean["obs_speed"]),
                                mean["gap"], mean["obs_gap"], _rel(mean["gap"], mean["obs_gap"]), int(m["collisions"])])
    driver_rows.sort(key=lambda r: (r[0], list(models).index(r[1])))
    blocks = [
        _text(note),
        _table("Leader replay, all drivers", ["source", "drivers", "segments", "replayed steps", "median spacing RMSE (m)",
                                              "mean spacing RMSE (m)", "median spacing NRMSE", "median speed RMSE (m/s)",
                                              "avg speed err (%)", "mean gap err (%)", "collisions (segments)"], summary_rows),
        _table("Per driver", ["driver", "source", "segments", "spacing RMSE (m)", "spacing NRMSE", "speed RMSE (m/s)",
                              "avg speed (m/s)", "observed avg speed (m/s)", "avg speed err (%)", "mean gap (m)",
                              "observed mean gap (m)", "mean gap err (%)", "collisions"], driver_rows),
    ]
    drivers = sorted(next(iter(replayed.values()))["driver_id"].unique())[:REPLAY_DRIVERS]
    panels = _first_segments(replayed, drivers)
    if panels:
        figures.spacing_panels(panels, out / "fig_reproduction_replay.png")
        blocks.append(_figure("fig_reproduction_replay.png", "Observed and simulated spacing under leader replay, first segment of "
                              f"the first {len(panels)} drivers"))
    summary = {"mode": "leader replay", "scenario": "leader_replay", "sources": sources,
               "segments": int(replay_metrics(next(iter(replayed.values())))["segments"].sum())}
    return [{"id": "reproduction", "title": "Reproduction", "blocks": blocks}], summary


# --------------------------------------------------------------------------------------------
# Embedding, calibration, crosscheck, provenance
# --------------------------------------------------------------------------------------------


def _embedding_section(model, out: Path) -> dict | None:
    vectors = np.asarray(model.style_vectors, dtype=float)
    if model.algo != "stylebc" or len(vectors) == 0:
        return None
    rows = np.asarray(model.driver_rows)
    points = vectors[rows]  # one point per driver
    centred = points - points.mean(axis=0)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    k = min(2, vt.shape[0])
    xy = np.zeros((len(points), 2))
    xy[:, :k] = centred @ vt[:k].T
    var = s**2
    explained = (var / var.sum()) if var.sum() > 0 else np.zeros_like(var)
    explained = np.r_[explained, np.zeros(2)][:2]
    styles = [model.driver_styles.get(d) or "" for d in model.driver_ids]
    figures.embedding(xy, list(model.driver_ids), styles, explained, out / "fig_embedding.png")
    facts = [["drivers", len(points)], ["style vectors (N)", int(len(vectors))], ["style dimension (d)", int(vectors.shape[1])],
             ["variance explained by PC1 (%)", float(100 * explained[0])], ["variance explained by PC2 (%)", float(100 * explained[1])]]
    coords = [[d, st, float(x), float(y)] for d, st, (x, y) in zip(model.driver_ids, styles, xy)]
    return {"id": "embedding", "title": "Style embedding", "blocks": [
        _table("Principal components of the style vectors", ["quantity", "value"], facts),
        _figure("fig_embedding.png", "The drivers' style vectors on their first two principal components (numpy SVD), coloured by style"),
        _table("Coordinates", ["driver", "style", "PC1", "PC2"], coords),
    ]}


def _calibration_section(profile_rows: list[dict], model, table: pd.DataFrame, out: Path) -> dict:
    from driverstyle.replay import leader_replay
    from driverstyle.types import IDMParams

    profile_rows = sorted(profile_rows, key=lambda r: str(r["driver_id"]))
    per_driver = [[str(r["driver_id"]), r.get("style"), *(float(r[k]) for k in IDM_KEYS), r.get("spacing_rmse"), r.get("spacing_nrmse")]
                  for r in profile_rows]
    blocks = [_table("Fitted IDM parameters per driver (leader replay in SUMO)",
                     ["driver", "style", *IDM_HEADERS, "spacing RMSE (m)", "spacing NRMSE"], per_driver)]
    truths = [(r, model.idm_params.get(str(r["driver_id"]))) for r in profile_rows]
    if any(t for _, t in truths):
        rec = [[str(r["driver_id"]), *(None if not t else 100.0 * (float(r[k]) - t[f"idm_{k}"]) / t[f"idm_{k}"] for k in IDM_KEYS)]
               for r, t in truths]
        blocks.append(_table("Recovery: fitted − true, relative to true (%)", ["driver", *IDM_HEADERS], rec))
    fitted_lc = [r for r in profile_rows if r.get("lane_change")]  # profiles of a table with lane changes
    if fitted_lc:
        from driverstyle.sim.lc2013 import LC2013_PARAMS

        def figure(r, which, key):
            return ((r.get("lane_change_fit") or {}).get(which) or {}).get(key)

        blocks.append(_table(
            "Fitted LC2013 lane changes per driver (probe road in SUMO)",
            ["driver", "style", *LC2013_PARAMS, "recorded /km", "simulated /km", "lead gap rec / sim (m)", "lag gap rec / sim (m)"],
            [[str(r["driver_id"]), r.get("style"), *(r["lane_change"].get(k) for k in LC2013_PARAMS),
              figure(r, "recorded", "per_km"), figure(r, "simulated", "per_km"),
              _pair(figure(r, "recorded", "lead_gap"), figure(r, "simulated", "lead_gap")),
              _pair(figure(r, "recorded", "lag_gap"), figure(r, "simulated", "lag_gap"))] for r in fitted_lc]))
    styles = sorted({str(r.get("style")) for r in profile_rows if r.get("style")})
    if styles:
        rows = []
        for style in styles:
            group = [r for r in profile_rows if r.get("style") == style]
            rows.append([style, len(group), *(float(np.mean([float(r[k]) for r in group])) for k in IDM_KEYS)])
        blocks.append(_table("Mean parameters per style", ["style", "drivers", *IDM_HEADERS], rows))
        values = {k: {s: [float(r[k]) for r in profile_rows if r.get("style") == s] for s in styles} for k in IDM_KEYS}
        figures.parameters_per_style(values, dict(zip(IDM_KEYS, IDM_HEADERS)), out / "fig_calibration_params.png")
        blocks.append(_figure("fig_calibration_params.png", "Distribution of the fitted IDM parameters per style"))

    # Observed against simulated spacing for a few drivers (one per style first).
    known = set(table["driver_id"].astype(str))
    chosen: list[str] = []
    for r in profile_rows:
        d = str(r["driver_id"])
        if d in known and (r.get("style") not in {p.get("style") for p in profile_rows if str(p["driver_id"]) in chosen}):
            chosen.append(d)
    chosen = (chosen + [str(r["driver_id"]) for r in profile_rows if str(r["driver_id"]) in known and str(r["driver_id"]) not in chosen])[:REPLAY_DRIVERS]
    idm = {str(r["driver_id"]): IDMParams(*(float(r[k]) for k in IDM_KEYS)) for r in profile_rows}
    replayed = None
    if chosen:
        try:
            replayed = leader_replay(table[table["driver_id"].astype(str).isin(chosen)], idm=idm, progress=False)
        except DriverstyleError as exc:
            blocks.append(_text(f"No leader replay of the demonstrations: {exc}"))
    if replayed is not None and len(replayed):
        panels = _first_segments({"calibrated IDM (SUMO)": replayed}, chosen)
        figures.spacing_panels(panels, out / "fig_calibration_replay.png")
        blocks.append(_figure("fig_calibration_replay.png", "Observed and simulated spacing under leader replay, first segment of each driver shown"))
    return {"id": "calibration", "title": "Calibration", "blocks": blocks}


def _pair(a, b) -> str:
    """Two gaps (m) as one cell, "—" for a missing one."""
    return " / ".join("—" if v is None else f"{v:.1f}" for v in (a, b))


def _crosscheck_section(results: list[dict]) -> dict:
    columns = ["driver", "style", "avg speed SUMO (m/s)", "avg speed highway-env (m/s)", "mean gap SUMO (m)", "mean gap highway-env (m)",
               "distance SUMO (m)", "distance highway-env (m)", "replay gap RMSE (m)", "expert replay gap RMSE (m)",
               "collisions SUMO", "collisions highway-env"]

    def rows(native: bool) -> list[list]:
        out = []
        for r in results:
            m = (r.get("native") or {}) if native else r
            s, h = r["sumo"], m.get("highway_env") or {}
            out.append([r["driver_id"], r.get("style"), s.get("avg_speed"), h.get("avg_speed"), s.get("mean_gap"), h.get("mean_gap"),
                        s.get("total_distance"), h.get("total_distance"), m.get("replay_gap_rmse"), m.get("expert_replay_gap_rmse"),
                        s.get("collisions"), h.get("collisions")])
        return out

    blocks = [_text("The same learned drivers in SUMO and highway-env on the same episodes; replay: gap RMSE between the two simulators' "
                    "followers of one scripted leader.")]
    if any(r.get("native") for r in results):
        blocks += [_text("highway-env's native mode (its own IDM/MOBIL traffic, kinematics and neighbour search; the cross-simulator figure):"),
                   _table("crosscheck.json, native", columns, rows(True))]
    blocks += [_text("Matched mode (the control: SUMO's IDM and update order inside highway-env, agreement by construction):"),
               _table("crosscheck.json", columns, rows(False))]
    return {"id": "crosscheck", "title": "Cross-simulator consistency", "blocks": blocks}


def load_traffic(folder: Path) -> tuple[Path, dict]:
    """The output folder of ``driverstyle traffic`` (its traffic.json and PNGs)."""
    return _command_output(folder, "traffic.json", "traffic", lambda r: (r["columns"], r["experiments"].items()))


#: The Traffic section's tables: per experiment, (label, traffic.json key) of each column's figures.
_TRAFFIC_ROWS = {
    "ring": [("wave speed (km/h)", "wave_speed_kmh"), ("speed spread across cars (m/s)", "speed_spread"),
             ("stopped car-samples (share)", "stopped_share"), ("lowest speed (m/s)", "min_speed"), ("flow (veh/h)", "flow_veh_h"),
             ("minimum gap (m)", "min_gap"), ("collisions", "collisions")],
    "platoon": [("speed std, first follower (m/s)", "first_follower_speed_std"), ("speed std, last (m/s)", "last_speed_std"),
                ("growth last / first", "growth_last_over_first"), ("concave growth", "concave"), ("collisions", "collisions")],
    "bottleneck": [("discharge flow (veh/h/lane)", "discharge_flow_veh_h_lane"), ("queue, longest (m)", "queue_max_m"),
                   ("travel time, mean (s)", "travel_time_mean_s"), ("emergency-braking warnings", "emergency_braking_warnings"),
                   ("collisions", "collisions")],
    "fd": [("capacity (veh/h/lane)", "capacity_veh_h_lane"), ("critical density (veh/km/lane)", "critical_density_veh_km"),
           ("congested wave speed (km/h)", "congested_wave_speed_kmh"), ("collisions", "collisions")],
}


def _traffic_section(folder: Path, result: dict, out: Path) -> dict:
    """Traffic: each experiment's figures per column (learned, calibrated IDM, SUMO's default car)
    and its time-space diagrams side by side (copied from the traffic folder)."""
    columns = list(result["columns"])
    blocks = [_text("driverstyle traffic: the classic experiments with every car driven by the column's drivers "
                    f"({', '.join(f'{k}: {v}' for k, v in result['columns'].items())}).")]
    for name, found in result["experiments"].items():
        rows = [[label, *[(found.get(c) or {}).get(key) for c in columns]] for label, key in _TRAFFIC_ROWS.get(name, [])]
        blocks.append(_table(name, ["figure", *columns], rows))
        for key in ("time_space_png", "speed_std_png", "fd_png"):
            file = found.get(key)
            if file and (folder / file).is_file():
                shutil.copyfile(folder / file, out / f"traffic_{file}")
                figures.readable(out / f"traffic_{file}")
                blocks.append(_figure(f"traffic_{file}", f"{name}: {key.replace('_png', '').replace('_', ' ')}, columns side by side"))
        dense = found.get("dense_styles") if name == "platoon" else None
        for column, by_head in (dense or {}).items():
            dense_rows = [[head, style, v.get("speed"), v.get("gap"), v.get("time_headway"), d.get("order_kept")]
                          for head, d in by_head.items() for style, v in d["styles"].items()]
            blocks.append(_table(f"dense styles, {column}: equilibrium behind a head at constant speed",
                                 ["head speed", "style", "speed (m/s)", "gap (m)", "time headway (s)", "order of the demonstrations kept"], dense_rows))
    # The platoon slice's platoon-replay table (driverstyle platoon: spacing RMSE per chain
    # position, learned against calibrated IDM) goes here when its output is given.
    return {"id": "traffic", "title": "Traffic", "blocks": blocks}


def _versions() -> list[list]:
    from importlib.metadata import PackageNotFoundError, version

    from driverstyle import __version__

    rows = [["driverstyle", __version__], ["python", sys.version.split()[0]]]
    for label, dist in (("SUMO (libsumo)", "libsumo"), ("sumolib", "sumolib"), ("highway-env", "highway-env"),
                        ("torch", "torch"), ("numpy", "numpy"), ("pandas", "pandas"), ("matplotlib", "matplotlib")):
        try:
            rows.append([label, version(dist)])
        except PackageNotFoundError:
            rows.append([label, None])
    return rows


# --------------------------------------------------------------------------------------------
# The whole report
# --------------------------------------------------------------------------------------------


def compute_report(
    *,
    demos: Path,
    model: Path,
    profiles: Path | None,
    crosscheck: Path | None,
    out: Path,
    traffic: Path | None = None,
    seed: int,
    rollout_episodes: int,
    bc_model: Path | None,
    train_bc: bool,
    command: str | None,
) -> dict:
    """Every section of the report as the report.json dict, the figures written into ``out``
    (created). Inputs are checked before any simulation runs. A ``--demos`` table that is not
    the model's training table gives a :class:`ReportWarning` (and a warning on the page)."""
    from driverstyle.table import read_table

    if isinstance(rollout_episodes, bool) or not isinstance(rollout_episodes, int) or rollout_episodes < 1:
        raise ReportInputError(f"rollout_episodes must be a positive integer, got {rollout_episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ReportInputError(f"seed must be a non-negative integer, got {seed!r}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ReportInputError(f"{out}: exists and is not a folder")
    demos = need_file(Path(demos), "demonstrations")
    table = read_table(demos)
    the_model = load_model(Path(model), "model")
    inputs = {"demos": demos, "model": Path(model)}
    profile_rows = None
    if profiles is not None:
        profiles = Path(profiles)
        if profiles.suffix.lower() == ".xml":
            profiles = profiles.with_suffix(".json")
        profile_rows = load_profile_rows(profiles)
        inputs["profiles"] = profiles
    cross_rows = None
    if crosscheck is not None:
        inputs["crosscheck"], cross_rows = load_crosscheck(Path(crosscheck))
    traffic_result = None
    if traffic is not None:
        inputs["traffic"], traffic_result = load_traffic(Path(traffic))
    bc = None
    bc_source = "none"
    if bc_model is not None:
        bc = load_model(Path(bc_model), "BC model")
        inputs["bc_model"] = Path(bc_model)
        bc_source = "given (the bc_model input file)"
    check = training_check(table, the_model, demos, Path(model))
    if check["warning"]:
        warnings.warn(check["warning"], ReportWarning, stacklevel=3)
    if bc is None and train_bc and the_model.algo == "stylebc":
        from driverstyle.learn.train import train

        bc = train(table, algo="bc", config=the_model.config, progress=False)
        bc_source = "trained on the demonstrations with the model's hyper-parameters"
    out.mkdir(parents=True, exist_ok=True)

    sections = [_data_section(table, check["warning"])]
    if is_free_driving(table):
        reproduction, summary = _free_driving_sections(the_model, bc, table, out, seed=seed, episodes=rollout_episodes, check=check)
    else:
        reproduction, summary = _replay_sections(the_model, bc, table, out)
    sections += reproduction
    embedding = _embedding_section(the_model, out)
    if embedding is not None:
        sections.append(embedding)
    if profile_rows is not None:
        sections.append(_calibration_section(profile_rows, the_model, table, out))
    if cross_rows is not None:
        sections.append(_crosscheck_section(cross_rows))
    if traffic_result is not None:
        sections.append(_traffic_section(inputs["traffic"].parent, traffic_result, out))
    provenance = [
        ["generated at (UTC)", datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M:%S")],
        ["command", command if command is not None else " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])],
        ["reproduction", summary["mode"]],
        ["rollout seed", summary.get("rollout_seed")],
        ["model algorithm", the_model.algo],
        ["model training seed", int(the_model.config.seed)],
        ["model training epochs", int(the_model.config.epochs)],
        ["BC baseline", bc_source],
        ["demonstrations, content sha256", check["demos_sha256"]],
        ["model's training table, content sha256", check["model_table_sha256"]],
        ["demonstrations are the model's training table", check["demos_is_training_table"]],
    ]
    sections.append({"id": "provenance", "title": "Provenance", "blocks": [
        _table("Run", ["item", "value"], provenance),
        _table("Versions", ["package", "version"], _versions()),
        _table("Input files", ["input", "path", "sha256"], [[k, str(p), file_sha256(p)] for k, p in inputs.items()]),
    ]})
    checks = {k: v for k, v in check.items() if k != "warning"}
    return clean({"title": "driverstyle report", "format": "driverstyle-report", "version": 2, "reproduction": summary,
                  "checks": checks, "warnings": [check["warning"]] if check["warning"] else [], "sections": sections})
