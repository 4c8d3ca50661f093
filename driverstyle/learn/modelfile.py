"""The model file: :func:`save` and :func:`load` of a :class:`~driverstyle.learn.model.StyleBCModel`.

One torch file of plain tensors, str, int, float, list and dict, read back with
``torch.load(weights_only=True)``: a model file never runs code.
"""

from __future__ import annotations

import math
import os
import zipfile
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch

from driverstyle.learn.config import ALGOS, STYLED_ALGOS, TrainConfig
from driverstyle.learn.model import StyleBCModel
from driverstyle.learn.networks import StyleBCNet
from driverstyle.learn.observation import FEATURE_NAMES, n_features
from driverstyle.table import atomic_write
from driverstyle.types import DriverstyleError, ModelFileError

FORMAT_TAG = "driverstyle-model"
FORMAT_VERSION = 1


def save(model: StyleBCModel, path: str | os.PathLike) -> None:
    """Write ``model`` to ``path`` atomically: one torch file of plain tensors, str, int, float, list and dict."""
    net = model.net
    cpu = lambda state: {k: v.detach().cpu().clone() for k, v in state.items()}  # noqa: E731
    payload = {
        "format": FORMAT_TAG,
        "version": FORMAT_VERSION,
        "algo": model.algo,
        "config": model.config.to_dict(),
        "n_features": model.n_features,
        "feature_names": list(FEATURE_NAMES),
        "weights": {"target": cpu(net.target.state_dict()), "style": {} if net.style is None else cpu(net.style.state_dict())},
        "style_table": torch.from_numpy(model.style_vectors),
        "normalisation": cpu(net.normalisation()),
        # The lane-change head's buffers ({} without the head; its weights are in the policies').
        "lane_head": cpu(net.lane_normalisation()),
        "driver_ids": list(model.driver_ids),
        "driver_rows": [int(r) for r in model.driver_rows],
        "driver_styles": dict(model.driver_styles),
        "episode_rows": [[d, e, int(r)] for (d, e), r in model.episode_rows.items()],
        "dt": float(model.dt),
        "idm_params": {d: {k: float(v) for k, v in p.items()} for d, p in model.idm_params.items()},
        "driver_weights": [float(w) for w in model.driver_weights],
        "table_sha256": model.table_sha256,
        "finetune_config": None if model.finetune_config is None else dict(model.finetune_config),
        "reference_speed": model.reference_speed,
    }
    atomic_write(path, lambda tmp: torch.save(payload, tmp))


class _Damaged(Exception):
    """A model file with the driverstyle tag whose content does not fit together."""


def load(path: str | os.PathLike) -> StyleBCModel:
    """Read a model written by :func:`save`; anything else raises :class:`ModelFileError`."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: no such model file; write one with `driverstyle train TABLE --out {path.name}`")
    # torch.save writes a zip archive; anything else (text, random bytes) is named as such here,
    # rather than by torch's multi-line advice about weights_only.
    if not zipfile.is_zipfile(path):
        raise ModelFileError(f"{path}: not a driverstyle model file (not the zip archive `driverstyle train` writes)")
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
    except Exception:  # noqa: BLE001 - torch raises many kinds for foreign zips and pickled objects
        raise ModelFileError(f"{path}: not a driverstyle model file (a zip archive that is not plain torch tensors); "
                             "give a file written by `driverstyle train`") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_TAG:
        raise ModelFileError(f"{path}: not a driverstyle model (no {FORMAT_TAG!r} tag); give a file written by `driverstyle train`")
    if payload.get("version") != FORMAT_VERSION:
        raise ModelFileError(
            f"{path}: driverstyle model format version {payload.get('version')!r}, but this driverstyle reads version {FORMAT_VERSION}; retrain it with `driverstyle train`"
        )
    try:
        return _model_from_payload(payload)
    except (_Damaged, DriverstyleError, KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
        reason = f"missing {exc}" if isinstance(exc, KeyError) else _one_line(exc)
        raise ModelFileError(f"{path}: damaged driverstyle model ({reason}); retrain it with `driverstyle train`") from None


def _model_from_payload(payload: dict) -> StyleBCModel:
    algo = _typed(payload, "algo", str)
    if algo not in ALGOS:
        raise _Damaged(f"unknown algo {algo!r}")
    config_values = dict(_typed(payload, "config", dict))
    # A head written before the safety rule entered training was trained without it: keep it so
    # (its adapters still drop the refused draws). A missing lane_rest reads None: no rest.
    config_values.setdefault("lane_safety", False)
    # A head written before its MOBIL inputs read the neighbour features alone.
    config_values.setdefault("lane_incentive", False)
    # A head written before its weight decay was trained without it.
    config_values.setdefault("lane_weight_decay", 0.0)
    # A head written before its MOBIL prior was an MLP alone.
    config_values.setdefault("lane_prior", "none")
    # A mobil prior written before the driver's own IDM weighed its own gain used the rule's.
    config_values.setdefault("lane_own_gain", "reference")
    # A head written before the decision interval decided once per step.
    config_values.setdefault("lane_decision_interval", None)
    # Hyper-parameters added since the file was written take their defaults; a different
    # architecture shows up below, as weights that do not fit.
    config = TrainConfig.from_dict({f.name: config_values[f.name] for f in fields(TrainConfig) if f.name in config_values})
    n_in = _typed(payload, "n_features", int)
    if n_in != n_features(config.history):
        raise _Damaged(f"n_features={n_in} does not match history={config.history}")
    style_table = _typed(payload, "style_table", torch.Tensor)
    driver_ids = _typed(payload, "driver_ids", list)
    driver_rows = np.asarray(_typed(payload, "driver_rows", list), dtype=np.int64)
    n_styles = style_table.shape[0] if style_table.ndim == 2 else -1
    styled = algo in STYLED_ALGOS
    if styled and (style_table.shape != (n_styles, config.style_dim) or n_styles < 1):
        raise _Damaged(f"style table of shape {tuple(style_table.shape)}")
    if len(driver_rows) != len(driver_ids) or not all(isinstance(d, str) for d in driver_ids) or (styled and len(driver_rows) and not 0 <= driver_rows.min() <= driver_rows.max() < n_styles):
        raise _Damaged("driver ids and style rows do not match")
    dt = _typed(payload, "dt", float)
    if not math.isfinite(dt) or dt <= 0:
        raise _Damaged(f"dt={dt}")

    lane_head = payload.get("lane_head") or {}  # absent from files before the head: no head
    if not isinstance(lane_head, dict):
        raise _Damaged(f"lane_head is {type(lane_head).__name__}, not dict")
    net = StyleBCNet(n_features=n_in, n_styles=max(n_styles, 0), config=config, with_style=styled, lane_head=bool(lane_head))
    weights = _typed(payload, "weights", dict)
    net.target.load_state_dict(_without_prior_copy(weights["target"]))
    if net.style is not None:
        net.style.load_state_dict(_without_prior_copy(weights["style"]))
        net.style_table.weight.data.copy_(style_table)
    normalisation = _typed(payload, "normalisation", dict)
    for name, buffer in net.normalisation().items():
        value = normalisation[name]
        if not isinstance(value, torch.Tensor) or value.shape != buffer.shape:
            raise _Damaged(f"normalisation {name}")
        buffer.copy_(value)
    for name, buffer in net.lane_normalisation().items():
        value = lane_head[name]
        if not isinstance(value, torch.Tensor) or value.shape != buffer.shape:
            raise _Damaged(f"lane_head {name}")
        buffer.copy_(value)
    episode_rows = {(str(d), str(e)): int(r) for d, e, r in _typed(payload, "episode_rows", list)}
    return StyleBCModel(
        algo=algo,
        config=config,
        net=net,
        driver_ids=list(driver_ids),
        driver_rows=driver_rows,
        driver_styles=dict(_typed(payload, "driver_styles", dict)),
        dt=dt,
        idm_params=dict(_typed(payload, "idm_params", dict)),
        episode_rows=episode_rows,
        driver_weights=np.asarray(payload.get("driver_weights", [1.0] * len(driver_ids)), dtype=np.float64),
        table_sha256=_table_hash(payload.get("table_sha256")),  # absent from older files: None
        finetune_config=payload.get("finetune_config"),
        reference_speed=_reference_speed(payload.get("reference_speed")),  # absent from older files: None
    )


#: Keys of the copy of the normalisation that files written before the prior read the network's
#: own (driverstyle 5d1b9b2 and earlier) hold among a policy's weights. They always equalled the
#: file's ``normalisation`` (set together by set_normalisation), which is the one kept.
_OLD_PRIOR_COPY = tuple(f"prior.{name}" for name in ("obs_mean", "obs_std", "act_mean", "act_std"))


def _without_prior_copy(state: dict) -> dict:
    return {k: v for k, v in state.items() if k not in _OLD_PRIOR_COPY}


def _table_hash(value) -> str | None:
    if value is not None and not (isinstance(value, str) and len(value) == 64):
        raise _Damaged(f"table_sha256 is {value!r}, not a sha256 hex digest")
    return value


def _reference_speed(value) -> float | None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
        raise _Damaged(f"reference_speed is {value!r}, not a speed in m/s")
    return None if value is None else float(value)


def _typed(payload: dict, key: str, kind: type):
    value = payload[key]
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise _Damaged(f"{key} is {type(value).__name__}, not {kind.__name__}")
    return value


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 160 else text[:157] + "..."
