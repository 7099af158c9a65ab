"""DeepKoopman -> CasADi export, and the DeepKoopman model folder.

The encoder (with the state scaling and the (sin, cos) angle features) and the decoder are rebuilt
layer by layer as CasADi Functions from the float64 values of the trained weights, so a saved
model lifts, predicts and drives MPC without torch. The folder is the LiftedModel's (model.json and
matrices.npz: what ``kp.load`` reads; see :mod:`koopoc.koopman.folder`) plus what restores the
torch model: config.json, weights.pt, scaling.json, history.json, all hashed in model.json.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import casadi as ca
import numpy as np
import torch
from torch import nn

from ..errors import ArgumentError, FileError, KoopocError, as_names, check_choice, check_positive
from . import folder as model_folder, writer
from .base import LiftedModel
from .network import DenseLift, casadi_activation

logger = logging.getLogger(__name__)

CONFIG_FILE, WEIGHTS_FILE, SCALING_FILE, HISTORY_FILE = "config.json", "weights.pt", "scaling.json", "history.json"
FORMAT, FORMAT_VERSION = "koopoc.DeepKoopman", 1


def _numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().to(torch.float64).numpy()


def mlp_expression(sequential: nn.Sequential, h):
    """Apply a torch Sequential of Linear and activation layers to the CasADi column ``h``."""
    for module in sequential:
        if isinstance(module, nn.Linear):
            h = ca.mtimes(ca.DM(_numpy(module.weight)), h) + ca.DM(_numpy(module.bias))
        else:
            h = casadi_activation(_activation_name(module), h)
    return h


def lift_function(net, symbolic: str = "MX") -> ca.Function:
    """CasADi ``lift``: x (physical) -> y, as ``net.encode`` computes it in float64."""
    return dense_lift(net).function(symbolic)


def decode_function(net, symbolic: str = "MX") -> ca.Function:
    """CasADi ``decode``: y -> x (physical): the read-out C y, or the decoder network."""
    check_choice(symbolic, "symbolic", ("MX", "SX"))
    sym = ca.MX if symbolic == "MX" else ca.SX
    y = sym.sym("y", net.k)
    mean, std = ca.DM(_numpy(net.x_mean)), ca.DM(_numpy(net.x_std))
    if net.include_state:
        x = std * y[:net.nx]
    else:
        x = mean + std * mlp_expression(net.decoder, y)
    return ca.Function("decode", [y], [x], ["y"], ["x"])


def to_lifted(model, symbolic: str = "MX") -> LiftedModel:
    """The :class:`~koopoc.LiftedModel` of a fitted DeepKoopman (kind "deep_koopman").

    ``lift`` and ``decode`` are CasADi Functions (MX graphs by default; SX on request, which
    makes larger C code) with the scaling and angle features inside, so they take and give
    physical units. A, B (for physical inputs) and C are float64 numpy arrays; C is
    [diag(x_std) 0] for a state-inclusive lift, the least-squares read-out of
    ``refit(..., readout=True)``, or None.

    Examples
    --------
    >>> import koopoc as kp
    >>> data = kp.data.dubins_bezier(n_traj=3, n_points=40, seed=0)
    >>> model = kp.DeepKoopman(4, 2, num_real=2, num_complex_pairs=1, widths=(8,)).fit(data, epochs=1)
    >>> model.to_lifted()
    LiftedModel(kind='deep_koopman', nx=4, nu=2, k=8, dt=0.01, linear_readout=True)
    """
    model.require_fitted()
    net = model.torch_module(torch.float64)
    info = {"config": model.config, "training": model.fit_info,
            "k": net.k, "encoder_angles": list(net.angles),
            "encoder_states": list(net.encoder_states), "dense_A": net.A_dense is not None}
    return LiftedModel(lift_function(net, symbolic), decode_function(net, symbolic), model.A, model.B, model.C,
                       dt=model.dt, N=model.N, state_names=model.state_names, input_names=model.input_names,
                       angles=model.data_angles, x_mean=_numpy(net.x_mean), x_std=_numpy(net.x_std),
                       kind="deep_koopman", info=_json_safe(info), lift_network=dense_lift(net))


def dense_lift(net) -> DenseLift:
    """The network's lift in numpy (the re-lifted prediction's fast path)."""
    layers = [m for m in net.encoder if isinstance(m, nn.Linear)]
    return DenseLift([_numpy(m.weight) for m in layers], [_numpy(m.bias) for m in layers],
                     net_activation(net), _numpy(net.x_mean), _numpy(net.x_std), net.encoder_states, net.angles,
                     net.include_state)


def _activation_name(module: nn.Module) -> str:
    name = type(module).__name__.lower()
    if name not in ("relu", "elu", "tanh"):
        raise ArgumentError(f"activation: expected ReLU, ELU or Tanh layers, got {type(module).__name__}")
    return name


def net_activation(net) -> str:
    """The name ("relu", "elu", "tanh") of the encoder's activation."""
    kinds = {type(m).__name__.lower() for m in net.encoder if not isinstance(m, nn.Linear)}
    if len(kinds) > 1 or not kinds <= {"relu", "elu", "tanh"}:
        raise ArgumentError(f"activation: expected one of ReLU, ELU, Tanh throughout the encoder, got {sorted(kinds)}")
    return kinds.pop() if kinds else "tanh"


def _json_safe(obj):
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def save(model, folder) -> Path:
    """Write the LiftedModel files plus config.json, weights.pt, scaling.json, history.json, all
    hashed in model.json, replacing an earlier model in ``folder`` whole."""
    net = model.require_fitted()
    folder = Path(folder)
    lifted = model.to_lifted()
    config = {"format": FORMAT, "format_version": FORMAT_VERSION, "settings": model.config, "dt": model.dt,
              "state_names": list(model.state_names), "input_names": list(model.input_names),
              "data_angles": list(model.data_angles), "encoder_angles": list(net.angles),
              "encoder_states": list(net.encoder_states), "fit_info": _json_safe(model.fit_info)}
    with writer.replacing(folder) as tmp:
        (tmp / CONFIG_FILE).write_text(json.dumps(config, indent=2))
        torch.save({k: v.detach().cpu() for k, v in net.state_dict().items()}, tmp / WEIGHTS_FILE)
        (tmp / SCALING_FILE).write_text(json.dumps(model.scaling.to_dict(), indent=1))
        (tmp / HISTORY_FILE).write_text(json.dumps(_json_safe(model.history), indent=1))
        writer.write_into(lifted, tmp)
    return folder


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileError(f"{path}: missing (expected a DeepKoopman model folder written by save)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FileError(f"{path}: corrupt ({exc})") from None


def load(cls, folder):
    """Restore a DeepKoopman saved by :func:`save` (weights through ``torch.load(weights_only=True)``)."""
    from ..data.trajectories import Scaling

    folder = Path(folder)
    model_folder.verified_header(folder)       # every file as saved, before any is read
    path = folder / CONFIG_FILE
    config = _read_json(path)
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise FileError(f"{path}: not a DeepKoopman config (format "
                        f"{config.get('format') if isinstance(config, dict) else None!r})")
    if config.get("format_version") != FORMAT_VERSION:
        raise FileError(f"{path}: format version {config.get('format_version')!r}, this koopoc reads {FORMAT_VERSION}")
    try:
        settings = dict(config["settings"])
        model = cls(**{**settings, "angles": None})
        model.config["angles"] = settings["angles"]
        model.build_network(tuple(config["encoder_angles"]), tuple(config.get("encoder_states", range(model.nx))))
        model.dt, model.data_angles = float(config["dt"]), tuple(config["data_angles"])
        model.state_names, model.input_names = tuple(config["state_names"]), tuple(config["input_names"])
        model.fit_info = dict(config.get("fit_info") or {})
        check_positive(model.dt, "dt")
        as_names(model.state_names, model.nx, "x", "state_names")
        as_names(model.input_names, model.nu, "u", "input_names")
    except (KeyError, TypeError, ValueError) as exc:  # KoopocError is a ValueError
        raise FileError(f"{path}: invalid or incompatible settings ({type(exc).__name__}: {exc})") from None
    wpath = folder / WEIGHTS_FILE
    try:
        state = torch.load(wpath, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise FileError(f"{wpath}: missing (expected the network weights)") from None
    except Exception as exc:  # truncated zip, foreign pickle content refused by weights_only, ...
        raise FileError(f"{wpath}: corrupt or not a weights file ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    if not isinstance(state, dict) or not state or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise FileError(f"{wpath}: expected a state_dict of tensors, got {type(state).__name__}"
                        f"{' (empty)' if isinstance(state, dict) and not state else ''}")
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise FileError(f"{wpath}: expected finite weights, got NaN or inf in {bad[:4]}")
    try:
        dtype = next(iter(state.values())).dtype
        model.net.to(dtype)
        if "A_dense" in state:   # a dense refit replaced the block form: make room for it
            model.net.A_dense = nn.Parameter(torch.zeros_like(state["A_dense"], dtype=dtype))
        if "C_readout" in state:
            model.net.C_readout = torch.zeros_like(state["C_readout"], dtype=dtype)
        model.net.load_state_dict(state)
    except (RuntimeError, StopIteration, AttributeError) as exc:
        raise FileError(f"{wpath}: incompatible with {CONFIG_FILE} ({str(exc).splitlines()[0]})") from None
    model.net.eval()
    spath = folder / SCALING_FILE
    try:
        model.scaling = Scaling.from_dict(_read_json(spath))
    except (KoopocError, TypeError, ValueError) as exc:
        raise FileError(f"{spath}: {exc}" if str(spath) not in str(exc) else str(exc)) from None
    hpath = folder / HISTORY_FILE
    model.history = _read_json(hpath) if hpath.exists() else []
    if not isinstance(model.history, list):
        raise FileError(f"{hpath}: expected a list of epochs, got {type(model.history).__name__}")
    return model
