"""``driverstyle report``: one self-contained HTML page over demonstrations, a model and its checks.

:func:`build_report` writes ``out/index.html``, its figures as PNG files beside it (referenced
relatively, so the folder opens offline and can be moved or zipped), and ``out/report.json``.
The page is rendered from the very dict that ``report.json`` holds: every number on the page is
a value of that file, formatted by :func:`fmt` (floats with three decimals, integers as they are).

Sections (an optional input that is not given removes its section):

- **Data**: drivers, styles, episodes, durations, sources; Table-2 statistics per style and driver.
- **Reproduction**: the experts (SUMO's IDM with each driver's true parameters, on the rollout
  seeds, when the model knows them), the Style BC model and plain BC driven in SUMO on the same
  seeds; relative errors against the experts (against the demonstrations when the model knows
  no true parameters). BC is the ``bc_model`` given, or else trained on the demonstrations with
  the Style BC model's own hyper-parameters (``train_bc=False`` leaves it out).
- **Time series** (the paper's Fig. 8): speed, gap and distance against time per style.
- **Style embedding**: the style vectors projected on their first two principal components.
- **Calibration** (``profiles``): fitted IDM parameters per driver, fit errors, observed against
  simulated spacing under leader replay, parameter distributions per style.
- **Cross-simulator consistency** (``crosscheck``): the ``crosscheck.json`` table.
- **Provenance**: versions, seeds, the command, sha256 of the input files.
"""

from __future__ import annotations

import hashlib
import html
import json
import math
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pandas as pd

from driverstyle.table import atomic_write
from driverstyle.types import DriverstyleError

#: Figure size, inches, and resolution, dots per inch: 800×450 px reads on a laptop screen.
FIG_SIZE = (8.0, 4.5)
FIG_DPI = 100
STAT_COLUMNS = ("episodes", "avg_speed", "mean_gap", "total_distance", "collisions")
STAT_HEADERS = ("episodes", "avg speed (m/s)", "mean gap (m)", "total distance (m)", "collisions")
IDM_KEYS = ("accel", "decel", "tau", "min_gap", "desired_speed", "delta")
IDM_HEADERS = ("a (m/s²)", "b (m/s²)", "T (s)", "s0 (m)", "v0 (m/s)", "δ")
REPLAY_DRIVERS = 3  # drivers whose observed and simulated spacing are plotted


class ReportInputError(DriverstyleError):
    """An input of the report is missing or is not what it should be."""


# --------------------------------------------------------------------------------------------
# Formatting: the single rule by which report.json values become text on the page
# --------------------------------------------------------------------------------------------


def fmt(value) -> str:
    """Text of one value on the page: ``—`` for None/NaN, floats with three decimals."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def _clean(value):
    """JSON-safe copy: numpy scalars to Python, NaN/inf to None."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(float(value)) else None
    return value


def _table(title: str, columns: list[str], rows: list[list]) -> dict:
    return {"type": "table", "title": title, "columns": list(columns), "rows": _clean(rows)}


def _figure(file: str, caption: str) -> dict:
    return {"type": "figure", "file": file, "caption": caption}


def _text(text: str) -> dict:
    return {"type": "text", "text": text}


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _need_file(path: Path, what: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise ReportInputError(f"{path}: no such {what} file")
    return path


def _load_model(path: Path, what: str):
    from driverstyle.learn.model import load

    return load(_need_file(path, what))


def _load_crosscheck(folder: Path) -> tuple[Path, list[dict]]:
    folder = Path(folder)
    path = folder / "crosscheck.json" if folder.is_dir() else folder
    if not path.is_file():
        raise ReportInputError(f"{folder}: no crosscheck.json there (give the folder written by driverstyle crosscheck)")
    try:
        rows = json.loads(path.read_text())
        for r in rows:
            r["driver_id"], r["sumo"]["avg_speed"], r["highway_env"]["avg_speed"], r["replay_gap_rmse"]  # noqa: B018
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ReportInputError(f"{path}: not a driverstyle crosscheck.json ({type(exc).__name__}: {exc})") from None
    return path, rows


def _load_profile_rows(path: Path) -> list[dict]:
    path = _need_file(path, "profiles")
    try:
        rows = json.loads(path.read_text())
        for r in rows:
            str(r["driver_id"]), [float(r[k]) for k in IDM_KEYS]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ReportInputError(f"{path}: not a driverstyle profiles.json ({type(exc).__name__}: {exc})") from None
    return rows


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------


def _stat_rows(rows: list[dict], *prefix) -> list[list]:
    return [[*prefix, r["group"], *(r[k] for k in STAT_COLUMNS)] for r in rows]


def _episode_durations(table: pd.DataFrame) -> pd.Series:
    """Duration of each episode, s: its rows × dt."""
    from driverstyle.metrics import episode_stats

    eps = episode_stats(table)
    return eps["rows"] * eps["dt"]


def _data_section(table: pd.DataFrame) -> dict:
    from driverstyle.metrics import group_stats

    durations = _episode_durations(table)
    has_style = "style" in table.columns and table["style"].notna().any()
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
    blocks = [_table("Demonstrations", ["quantity", "value"], facts)]
    if has_style:
        blocks.append(_table("Per style (Table 2)", ["style", *STAT_HEADERS], _stat_rows(group_stats(table, by="style"))))
    blocks.append(_table("Per driver", ["driver", *STAT_HEADERS], _stat_rows(group_stats(table, by="driver"))))
    return {"id": "data", "title": "Data", "blocks": blocks}


def _rel(value, reference):
    if value is None or reference is None or reference == 0:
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


def _plot_time_series(style: str, tables: dict[str, pd.DataFrame], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12.0, 4.0), dpi=FIG_DPI)
    for source, rows in tables.items():
        series = _time_series(rows)
        for ax, key in zip(axes, ("speed", "gap", "distance")):
            ax.plot(series.index, series[key], label=source, linestyle="--" if source.startswith("expert") or source == "demonstrations" else "-")
    for ax, label in zip(axes, ("speed (m/s)", "gap to leader (m)", "distance travelled (m)")):
        ax.set_xlabel("time (s)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize="small")
    fig.suptitle(f"{style}: mean over the style's episodes")
    fig.tight_layout()
    _save(fig, path)


def _reproduction_sections(model, bc, table: pd.DataFrame, out: Path, *, seed: int, episodes: int) -> list[dict]:
    from driverstyle.drive import drive, drive_experts
    from driverstyle.metrics import group_stats

    durations = _episode_durations(table)
    duration = float(round(durations.median(), 6))
    drivers = list(model.driver_ids)
    with_experts = bool(drivers) and all(d in model.idm_params for d in drivers)
    label = {"stylebc": "Style BC", "bc": "BC", "gail": "GAIL", "infogail": "InfoGAIL"}.get(model.algo, model.algo)
    try:
        rollouts = {}
        if with_experts:
            rollouts["expert"] = drive_experts(model, drivers, episodes=episodes, duration=duration, seed=seed)
        rollouts[label] = drive(model, all_drivers=True, episodes=episodes, duration=duration, seed=seed, progress=False)
        if bc is not None:
            rollouts["BC"] = drive(bc, all_drivers=True, episodes=episodes, duration=duration, seed=seed, progress=False)
    except DriverstyleError as exc:
        return [{"id": "reproduction", "title": "Reproduction", "blocks": [_text(f"The model could not be driven in SUMO: {exc}")]}]
    tables = {name: r.table for name, r in rollouts.items()}
    reference = "expert"
    if not with_experts:
        reference = "demonstrations"
        tables = {"demonstrations": table, **tables}
    facts = [
        ["rollout episodes per driver", int(episodes)],
        ["rollout duration (s)", duration],
        ["rollout seed", int(seed)],
        *[[f"collisions, {name}", int(r.collisions)] for name, r in rollouts.items()],
    ]
    headers = ["source", *STAT_HEADERS, "avg speed err (%)", "mean gap err (%)", "distance err (%)"]
    note = ("Experts: SUMO's IDM with each driver's true parameters, on the same seeds as the learned drivers. "
            if with_experts else "The model knows no true IDM parameters: errors are against the demonstrations (other traffic). ")
    note += ("BC: plain behaviour cloning, no style input. " if bc is not None else "No BC baseline. ")
    note += "Relative errors are (learned − reference) / reference."
    blocks = [_text(note), _table("Rollouts", ["quantity", "value"], facts)]
    has_style = table["style"].notna().any() if "style" in table.columns else False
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
            _plot_time_series(style, {src: t[t["style"].astype(str) == style] for src, t in tables.items()}, out / name)
            figs.append(_figure(name, f"{style}: speed, gap and distance against time, {reference} and cloned drivers"))
        sections.append({"id": "timeseries", "title": "Time series per style", "blocks": figs})
    return sections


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

    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, ax = plt.subplots(figsize=FIG_SIZE, dpi=FIG_DPI)
    for style in sorted(set(styles)):
        mask = np.array([s == style for s in styles])
        ax.scatter(xy[mask, 0], xy[mask, 1], label=style or "(no style)", s=50)
    for (x, y), d in zip(xy, model.driver_ids):
        ax.annotate(d, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.set_xlabel(f"PC1 of the style vectors ({100 * explained[0]:.1f} % of variance)")
    ax.set_ylabel(f"PC2 ({100 * explained[1]:.1f} % of variance)")
    ax.legend(loc="best", fontsize="small")
    ax.grid(alpha=0.3)
    ax.set_title("Style embedding: one point per driver")
    fig.tight_layout()
    _save(fig, out / "fig_embedding.png")
    facts = [["drivers", len(points)], ["style vectors (N)", int(len(vectors))], ["style dimension (d)", int(vectors.shape[1])],
             ["variance explained by PC1 (%)", float(100 * explained[0])], ["variance explained by PC2 (%)", float(100 * explained[1])]]
    coords = [[d, st, float(x), float(y)] for d, st, (x, y) in zip(model.driver_ids, styles, xy)]
    return {"id": "embedding", "title": "Style embedding", "blocks": [
        _table("Principal components of the style vectors", ["quantity", "value"], facts),
        _figure("fig_embedding.png", "The drivers' style vectors on their first two principal components (numpy SVD), coloured by style"),
        _table("Coordinates", ["driver", "style", "PC1", "PC2"], coords),
    ]}


def _calibration_section(profile_rows: list[dict], model, table: pd.DataFrame, out: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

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
    styles = sorted({str(r.get("style")) for r in profile_rows if r.get("style")})
    if styles:
        rows = []
        for style in styles:
            group = [r for r in profile_rows if r.get("style") == style]
            rows.append([style, len(group), *(float(np.mean([float(r[k]) for r in group])) for k in IDM_KEYS)])
        blocks.append(_table("Mean parameters per style", ["style", "drivers", *IDM_HEADERS], rows))
        fig, axes = plt.subplots(2, 3, figsize=(12.0, 6.5), dpi=FIG_DPI)
        for ax, key, header in zip(axes.flat, IDM_KEYS, IDM_HEADERS):
            for i, style in enumerate(styles):
                values = [float(r[key]) for r in profile_rows if r.get("style") == style]
                ax.scatter(np.full(len(values), i) + np.linspace(-0.08, 0.08, len(values)), values, label=style, s=30)
            ax.set_xticks(range(len(styles)), styles, fontsize=8)
            ax.set_ylabel(header)
            ax.grid(alpha=0.3)
        axes.flat[0].legend(loc="best", fontsize="small")
        fig.suptitle("Fitted IDM parameters per style, one point per driver")
        fig.tight_layout()
        _save(fig, out / "fig_calibration_params.png")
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
        fig, axes = plt.subplots(len(chosen), 1, figsize=(8.0, 2.6 * len(chosen) + 0.6), dpi=FIG_DPI, squeeze=False)
        for ax, d in zip(axes[:, 0], chosen):
            rows = replayed[replayed["driver_id"] == d]
            if len(rows):
                seg = rows[rows["segment"] == rows["segment"].iloc[0]]
                ax.plot(seg["t"], seg["gap"], label="calibrated IDM (SUMO)", linewidth=2.5, alpha=0.7)
                ax.plot(seg["t"], seg["obs_gap"], label="observed", linestyle="--", color="black", linewidth=1.2)
            ax.set_title(d, fontsize=10)
            ax.set_xlabel("time (s)")
            ax.set_ylabel("spacing (m)")
            ax.grid(alpha=0.3)
            ax.legend(loc="best", fontsize="small")
        fig.tight_layout()
        _save(fig, out / "fig_calibration_replay.png")
        blocks.append(_figure("fig_calibration_replay.png", "Observed and simulated spacing under leader replay, first segment of each driver shown"))
    return {"id": "calibration", "title": "Calibration", "blocks": blocks}


def _crosscheck_section(results: list[dict]) -> dict:
    rows = []
    for r in results:
        s, h = r["sumo"], r["highway_env"]
        rows.append([r["driver_id"], r.get("style"), s.get("avg_speed"), h.get("avg_speed"), s.get("mean_gap"), h.get("mean_gap"),
                     s.get("total_distance"), h.get("total_distance"), r.get("replay_gap_rmse"), r.get("expert_replay_gap_rmse"),
                     s.get("collisions"), h.get("collisions")])
    columns = ["driver", "style", "avg speed SUMO (m/s)", "avg speed highway-env (m/s)", "mean gap SUMO (m)", "mean gap highway-env (m)",
               "distance SUMO (m)", "distance highway-env (m)", "replay gap RMSE (m)", "expert replay gap RMSE (m)",
               "collisions SUMO", "collisions highway-env"]
    return {"id": "crosscheck", "title": "Cross-simulator consistency", "blocks": [
        _text("The same learned drivers in SUMO and highway-env on the same episodes; replay: gap RMSE between the two simulators' followers of one scripted leader."),
        _table("crosscheck.json", columns, rows),
    ]}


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
# HTML
# --------------------------------------------------------------------------------------------

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1200px;padding:0 1em;color:#222}
h1{margin-bottom:.2em} h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:.5em 0 1.5em;font-size:.9em}
th,td{border:1px solid #ddd;padding:.25em .6em;white-space:nowrap} th{background:#f3f3f3;text-align:left;white-space:normal;vertical-align:bottom}
.wrap{overflow-x:auto;max-width:100%}
td.num{text-align:right;font-variant-numeric:tabular-nums}
figure{margin:1em 0} img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.9em;color:#555} nav a{margin-right:1em} .note{color:#444}
"""


def _save(fig, path: Path) -> None:
    """Write a matplotlib figure as PNG atomically, then close it."""
    from matplotlib import pyplot as plt

    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    _readable(path)
    plt.close(fig)


def _readable(path: Path) -> None:
    """Give ``path`` the permissions of a normally created file (atomic_write's temp is 0600)."""
    import os

    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def render_html(report: dict) -> str:
    """The page of ``report`` (the report.json dict); every value goes through :func:`fmt`."""
    esc = html.escape
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             f"<title>{esc(report['title'])}</title><style>{_CSS}</style></head><body>",
             f"<h1>{esc(report['title'])}</h1>",
             "<nav>" + "".join(f'<a href="#{esc(s["id"])}">{esc(s["title"])}</a>' for s in report["sections"]) + "</nav>"]
    for section in report["sections"]:
        parts.append(f'<section id="{esc(section["id"])}"><h2>{esc(section["title"])}</h2>')
        for block in section["blocks"]:
            if block["type"] == "text":
                parts.append(f'<p class="note">{esc(block["text"])}</p>')
            elif block["type"] == "figure":
                parts.append(f'<figure><img src="{esc(block["file"])}" alt="{esc(block["caption"])}">'
                             f'<figcaption>{esc(block["caption"])}</figcaption></figure>')
            else:
                head = "".join(f"<th>{esc(c)}</th>" for c in block["columns"])
                body = "".join(
                    "<tr>" + "".join(f'<td{" class=num" if _is_number(v) else ""}>{esc(fmt(v))}</td>' for v in row) + "</tr>"
                    for row in block["rows"]
                )
                parts.append(f"<h3>{esc(block['title'])}</h3><div class=wrap><table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>")
        parts.append("</section>")
    parts.append("</body></html>")
    return "\n".join(parts)


# --------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------


def build_report(
    *,
    demos: Path,
    model: Path,
    profiles: Path | None = None,
    crosscheck: Path | None = None,
    out: Path,
    seed: int = 0,
    rollout_episodes: int = 3,
    bc_model: Path | None = None,
    train_bc: bool = True,
    command: str | None = None,
) -> Path:
    """Write ``out/index.html``, its PNG figures and ``out/report.json``; return the page's path.

    ``demos``: the demonstrations table the model learned from. ``model``: a Style BC (or BC)
    model.pt. ``profiles``: calibrate's profiles.json (or the .xml beside it). ``crosscheck``: the
    crosscheck output folder. ``seed`` seeds the rollouts, ``rollout_episodes`` per driver.
    ``bc_model``: a BC baseline; without one, BC is trained on ``demos`` with the model's
    hyper-parameters unless ``train_bc`` is False. ``command``: shown under Provenance
    (default: this process's command line).
    """
    from driverstyle.table import read_table

    if isinstance(rollout_episodes, bool) or not isinstance(rollout_episodes, int) or rollout_episodes < 1:
        raise ReportInputError(f"rollout_episodes must be a positive integer, got {rollout_episodes!r}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ReportInputError(f"{out}: exists and is not a folder")
    demos = _need_file(Path(demos), "demonstrations")
    table = read_table(demos)
    the_model = _load_model(Path(model), "model")
    inputs = {"demos": demos, "model": Path(model)}
    profile_rows = None
    if profiles is not None:
        profiles = Path(profiles)
        if profiles.suffix.lower() == ".xml":
            profiles = profiles.with_suffix(".json")
        profile_rows = _load_profile_rows(profiles)
        inputs["profiles"] = profiles
    cross_rows = None
    if crosscheck is not None:
        inputs["crosscheck"], cross_rows = _load_crosscheck(Path(crosscheck))
    bc = None
    bc_source = "none"
    if bc_model is not None:
        bc = _load_model(Path(bc_model), "BC model")
        inputs["bc_model"] = Path(bc_model)
        bc_source = "given (the bc_model input file)"
    elif train_bc and the_model.algo == "stylebc":
        from driverstyle.learn.train import train

        bc = train(table, algo="bc", config=the_model.config, progress=False)
        bc_source = "trained on the demonstrations with the model's hyper-parameters"
    out.mkdir(parents=True, exist_ok=True)

    sections = [_data_section(table)]
    sections += _reproduction_sections(the_model, bc, table, out, seed=seed, episodes=rollout_episodes)
    embedding = _embedding_section(the_model, out)
    if embedding is not None:
        sections.append(embedding)
    if profile_rows is not None:
        sections.append(_calibration_section(profile_rows, the_model, table, out))
    if cross_rows is not None:
        sections.append(_crosscheck_section(cross_rows))
    provenance = [
        ["generated at (UTC)", datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M:%S")],
        ["command", command if command is not None else " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])],
        ["rollout seed", int(seed)],
        ["model algorithm", the_model.algo],
        ["model training seed", int(the_model.config.seed)],
        ["model training epochs", int(the_model.config.epochs)],
        ["BC baseline", bc_source],
    ]
    sections.append({"id": "provenance", "title": "Provenance", "blocks": [
        _table("Run", ["item", "value"], provenance),
        _table("Versions", ["package", "version"], _versions()),
        _table("Input files", ["input", "path", "sha256"], [[k, str(p), _sha256(p)] for k, p in inputs.items()]),
    ]})
    report = _clean({"title": "driverstyle report", "format": "driverstyle-report", "version": 1, "sections": sections})
    atomic_write(out / "report.json", lambda tmp: tmp.write_text(json.dumps(report, indent=2, ensure_ascii=False)))
    page = out / "index.html"
    atomic_write(page, lambda tmp: tmp.write_text(render_html(report), encoding="utf-8"))
    _readable(out / "report.json")
    _readable(page)
    return page
