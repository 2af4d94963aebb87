"""Saving and loading the trained pair of CNNs: safetensors weights and a JSON model card.

A models directory holds ``dr.safetensors`` (N_dr), ``lp.safetensors`` (N_lp) and ``model_card.json``
(architecture parameters, training data, validation figures, package version). Weights are stored as
float16 (the N_lp has ~8 M parameters: ~16 MB) and loaded into float32 networks. Loading never unpickles
anything: safetensors holds raw tensors only, and every tensor's name and shape is checked against the
architecture named by the card, so a missing or mismatched file is a clear ``ValueError`` /
``FileNotFoundError``, not an error deep inside PyTorch.

The package's default pair lives in ``wamival/weights/`` (see :func:`load_default_models`).

A user's pair. ``--models module:function`` (and ``models = "module:function"`` in a campaign file)
calls ``function()``, which returns the two networks, ``(dr, lp)`` or ``{"dr": ..., "lp": ...}``, of any
architecture torch can run (:func:`load_user_models`). Their contract is that of the shipped pair: N_dr
takes (B, N + 1, dr_window, dr_window) windows to (B, 2) logits, N_lp (B, N + 1, lp_window, lp_window)
to (B, lp_output ** 2) logits. It is read from the networks (``n_previous``, ``window``, ``output``
attributes where they declare them, the first convolution's input channels, the output of a trial
batch), the configuration's ``cnn`` section filling in what they do not declare, and checked with a
clear error; the loader then records it on the networks as the shipped classes have it.
``wamival train --architecture module:function`` trains such a pair; its card names the function
(``architecture.source``), so loading that models directory builds the networks with it again.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from wamival.config import CNNConfig
from wamival.detect.cnn import DetectionRefinementNet, LocationPredictionNet
from wamival.errors import InputError, reading, require_file
from wamival.io import atomic_path, write_json_atomic
from wamival.plugins import is_function_spec, load_function

__all__ = [
    "ARCHITECTURE_KEYS",
    "CARD_FILE",
    "DR_FILE",
    "LP_FILE",
    "architecture",
    "build_user_pair",
    "check_contract",
    "check_models_match",
    "default_models_dir",
    "DetectorModels",
    "load_default_models",
    "load_models",
    "load_user_models",
    "resolve_models",
    "save_models",
]

DR_FILE = "dr.safetensors"
LP_FILE = "lp.safetensors"
CARD_FILE = "model_card.json"


@dataclass(frozen=True, eq=False)
class DetectorModels:
    """The trained N_dr and N_lp (in eval mode) with their model card.

    ``inference`` holds the copies prepared for fast inference, one per (precision, device), built on
    first use by :func:`wamival.detect.inference.inference_nets`.
    """

    dr: torch.nn.Module
    lp: torch.nn.Module
    card: dict[str, Any]
    inference: dict[tuple[str, str], Any] = field(default_factory=dict, repr=False)

    @property
    def n_previous(self) -> int:
        """N, the number of previous aligned frames in each window."""
        return self.dr.n_previous


#: The architecture parameters a card records, a loader reads and the ``cnn`` section must match.
ARCHITECTURE_KEYS = ("n_previous", "dr_window", "lp_window", "lp_output")


def architecture(dr: torch.nn.Module, lp: torch.nn.Module) -> dict[str, int]:
    """The architecture parameters a card records and a loader checks."""
    return {"n_previous": dr.n_previous, "dr_window": dr.window, "lp_window": lp.window,
            "lp_output": lp.output}


def _first_conv(net: torch.nn.Module) -> torch.nn.Conv2d | None:
    return next((m for m in net.modules() if isinstance(m, torch.nn.Conv2d)), None)


def check_contract(dr: torch.nn.Module, lp: torch.nn.Module, cnn: CNNConfig | dict[str, int], *,
                   source: str) -> dict[str, int]:
    """Read a pair's input and output contract and check it; record it on the networks.

    What a network declares (``n_previous``, ``window``, ``output``) is read; ``cnn`` (a configuration
    section or a card's architecture) fills in the rest. Checked: both networks take the same N; each
    network's first convolution takes N + 1 channels; N_dr maps (2, N + 1, dr_window, dr_window) zeros to
    (2, 2) and N_lp (2, N + 1, lp_window, lp_window) to (2, lp_output ** 2). Returns the architecture.

    Raises
    ------
    ValueError
        Naming ``source``, the network and what to change.
    """
    want = cnn if isinstance(cnn, dict) else {key: getattr(cnn, key) for key in ARCHITECTURE_KEYS}
    for name, net in (("N_dr", dr), ("N_lp", lp)):
        if not isinstance(net, torch.nn.Module):
            raise ValueError(f"{source}: {name} is a {type(net).__name__}, not a torch.nn.Module")
    n_dr, n_lp = (int(getattr(net, "n_previous", want["n_previous"])) for net in (dr, lp))
    if n_dr != n_lp:
        raise ValueError(f"{source}: N_dr takes N = {n_dr} previous frames but N_lp takes {n_lp}; "
                         "give both networks the same n_previous")
    arch = {"n_previous": n_dr, "dr_window": int(getattr(dr, "window", want["dr_window"])),
            "lp_window": int(getattr(lp, "window", want["lp_window"])),
            "lp_output": int(getattr(lp, "output", want["lp_output"]))}
    checks = (("N_dr", dr, arch["dr_window"], (2,), "window"),
              ("N_lp", lp, arch["lp_window"], (arch["lp_output"] ** 2,), "window / output"))
    for name, net, size, out_shape, keys in checks:
        conv = _first_conv(net)
        if conv is not None and conv.in_channels != n_dr + 1:
            raise ValueError(f"{source}: {name}'s first convolution takes {conv.in_channels} channels but "
                             f"a window has N + 1 = {n_dr + 1} (the current frame and N = {n_dr} previous "
                             "ones); build it for N + 1 channels or set cnn.n_previous")
        shape = (2, n_dr + 1, size, size)
        flags = [(m, m.training) for m in net.modules()]
        net.eval()
        try:
            with torch.no_grad():
                out = net(torch.zeros(shape))
        except Exception as exc:  # noqa: BLE001 - any failure of the user's forward is the same error
            raise ValueError(f"{source}: {name} does not take windows of shape {shape} "
                             f"({type(exc).__name__}: {exc}); build it for the cnn section's windows or "
                             f"declare its {keys}") from None
        finally:
            for m, flag in flags:
                m.training = flag
        if not isinstance(out, torch.Tensor) or tuple(out.shape) != (2, *out_shape):
            got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise ValueError(f"{source}: {name} maps windows of shape {shape} to {got}, but the detector "
                             f"needs (B, {out_shape[0]}) logits; change its last layer")
    for net, attrs in ((dr, {"n_previous": n_dr, "window": arch["dr_window"]}),
                       (lp, {"n_previous": n_dr, "window": arch["lp_window"], "output": arch["lp_output"]})):
        for key, value in attrs.items():
            if not hasattr(net, key):
                setattr(net, key, value)
    return arch


def build_user_pair(spec: str, cnn: CNNConfig | dict[str, int], *, option: str = "--models"
                    ) -> tuple[torch.nn.Module, torch.nn.Module, dict[str, Any]]:
    """Call the user's ``module:function``, check the pair's contract (:func:`check_contract`); return
    (dr, lp, architecture with ``source``)."""
    made = load_function(spec, option=option)()
    if isinstance(made, dict) and {"dr", "lp"} <= set(made):
        dr, lp = made["dr"], made["lp"]
    elif isinstance(made, (tuple, list)) and len(made) == 2:
        dr, lp = made
    else:
        raise ValueError(f"{option} {spec}: the function must return the pair (dr, lp) or "
                         f"{{'dr': ..., 'lp': ...}}, got {type(made).__name__}")
    arch = check_contract(dr, lp, cnn, source=f"{option} {spec}")
    return dr.eval(), lp.eval(), {**arch, "source": spec}


def load_user_models(spec: str, cnn: CNNConfig | None = None) -> DetectorModels:
    """A user's pair from ``module:function`` (see the module docstring), in eval mode; ``cnn`` fills in
    what the networks do not declare (the default ``cnn`` section when None)."""
    dr, lp, arch = build_user_pair(spec, cnn if cnn is not None else CNNConfig())
    return DetectorModels(dr, lp, {"architecture": arch})


def resolve_models(spec: str | os.PathLike[str] | None, cnn: CNNConfig | None = None) -> DetectorModels:
    """The models ``--models`` names: None for the shipped pair, ``module:function`` for a user's pair,
    else a models directory."""
    if spec is None:
        return load_default_models()
    if is_function_spec(str(spec)):
        return load_user_models(str(spec), cnn)
    return load_models(spec)


def check_models_match(models: DetectorModels, cnn: CNNConfig, *, context: str = "") -> None:
    """Raise ValueError, prefixed with ``context``, when the networks' architecture is not the one the
    configuration's ``cnn`` section asks for (N previous frames, window sizes, heat-map side)."""
    got = architecture(models.dr, models.lp)
    want = {key: getattr(cnn, key) for key in ARCHITECTURE_KEYS}
    if got != want:
        raise ValueError(f"{context}the models were trained for {got} but the configuration asks for {want}; "
                         "set the cnn section to match or train new models")


def save_models(directory: str | os.PathLike[str], dr: torch.nn.Module, lp: torch.nn.Module,
                card: dict[str, Any]) -> Path:
    """Write both networks (float16 safetensors) and ``model_card.json`` into ``directory``.

    The card gets an ``architecture`` entry from the networks (overwriting any given one).
    Returns the directory path.
    """
    if dr.n_previous != lp.n_previous:
        raise ValueError(f"N_dr takes N = {dr.n_previous} previous frames but N_lp takes {lp.n_previous}; "
                         "train both with the same cnn.n_previous")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    for net, name in ((dr, DR_FILE), (lp, LP_FILE)):
        tensors = {k: (v.detach().to(torch.float16) if v.is_floating_point() else v.detach()).contiguous()
                   for k, v in net.state_dict().items()}
        with atomic_path(directory / name) as tmp:
            save_file(tensors, str(tmp), metadata={"format": "pt", "dtype": "float16"})
    card = dict(card)
    source = (card.get("architecture") or {}).get("source")
    card["architecture"] = {**architecture(dr, lp), **({"source": source} if source else {})}
    write_json_atomic(directory / CARD_FILE, card)
    return directory


#: Weight dtypes a models directory may hold: the float16 the package writes, or float32.
WEIGHT_DTYPES = ("F16", "F32")


def _tensor_header(path: Path) -> dict[str, tuple[str, tuple[int, ...]]]:
    """``name -> (dtype, shape)`` of every tensor of a safetensors file, read from its header only."""
    if not path.is_file():
        if path.exists():
            raise InputError(f"{path} is a directory, not a weights file; give a safetensors file")
        raise FileNotFoundError(f"weights file {path} is missing; train models with `wamival train` or "
                                "point --models at a directory holding dr.safetensors and lp.safetensors")
    try:
        with safe_open(str(path), framework="pt") as fh:
            return {k: (fh.get_slice(k).get_dtype(), tuple(fh.get_slice(k).get_shape())) for k in fh.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise InputError(f"{path} is not a readable safetensors file ({exc}); re-train or re-copy "
                         "it") from None


def check_weights(path: Path, net: torch.nn.Module) -> None:
    """Check a weights file's header against ``net`` (which may live on the ``meta`` device, so that an
    architecture too large for memory is refused before anything is allocated): the same tensor names
    and shapes, float16 or float32 floating-point tensors, integer buffers as integers.

    Raises :class:`~wamival.errors.InputError` naming the file, the tensor and the fix.
    """
    header = _tensor_header(path)
    expected = net.state_dict()
    missing = sorted(set(expected) - set(header))
    extra = sorted(set(header) - set(expected))
    if missing or extra:
        raise InputError(f"{path} does not match the {type(net).__name__} architecture: missing "
                         f"{missing[:4] or 'none'}, unexpected {extra[:4] or 'none'}; it was written for "
                         "another network")
    for key, ref in expected.items():
        dtype, shape = header[key]
        if shape != tuple(ref.shape):
            raise InputError(f"{path}: tensor {key} has shape {shape} but the architecture in "
                             f"model_card.json needs {tuple(ref.shape)}; the card and weights disagree")
        if ref.is_floating_point() and dtype not in WEIGHT_DTYPES:
            raise InputError(f"{path}: tensor {key} is {dtype}; weights must be float16 or float32 "
                             "(F16/F32), as `wamival train` writes them")
        if not ref.is_floating_point() and not dtype.startswith(("I", "U")):
            raise InputError(f"{path}: tensor {key} is {dtype}; it is a counter and must be an integer")


def _load_into(net: torch.nn.Module, path: Path) -> None:
    check_weights(path, net)
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise InputError(f"{path} is not a readable safetensors file ({exc}); re-train or re-copy "
                         "it") from None
    expected = net.state_dict()
    for key in expected:
        if not torch.all(torch.isfinite(tensors[key].float())):
            raise InputError(f"{path}: tensor {key} holds NaN or infinity; re-train the models")
    net.load_state_dict({k: v.to(expected[k].dtype) for k, v in tensors.items()})
    net.eval()


def read_model_card(directory: Path) -> tuple[dict[str, Any], dict[str, int]]:
    """The model card of a models directory and its architecture parameters, checked.

    ``n_previous`` in 0..MAX_PREVIOUS and odd windows in 1..MAX_WINDOW px, ``lp_output`` dividing
    ``lp_window``: the sizes a network can be built with. Raises :class:`~wamival.errors.InputError`
    naming the card and the key.
    """
    card_path = directory / CARD_FILE
    if not card_path.exists():
        raise FileNotFoundError(f"{card_path} is missing; a models directory needs {CARD_FILE}, "
                                f"{DR_FILE} and {LP_FILE} (as written by `wamival train`)")
    what = "a model card (JSON object with architecture.n_previous, dr_window, lp_window, lp_output)"
    require_file(card_path, what)
    with reading(card_path, what):
        text = card_path.read_text(encoding="utf-8")
    try:
        card = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise InputError(f"{card_path} is not valid JSON ({exc}); give {what}") from None
    arch = card.get("architecture") if isinstance(card, dict) else None
    if not isinstance(arch, dict):
        raise InputError(f"{card_path} is not a valid model card (no architecture table); give {what}")
    params: dict[str, int] = {}
    for key, low, high in (("n_previous", 0, MAX_PREVIOUS), ("dr_window", 1, MAX_WINDOW),
                           ("lp_window", 1, MAX_WINDOW), ("lp_output", 1, MAX_WINDOW)):
        value = arch.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            raise InputError(f"{card_path}: architecture.{key} must be an integer in {low}..{high}, got "
                             f"{value!r}")
        params[key] = value
    for key in ("dr_window", "lp_window"):
        if params[key] % 2 == 0:
            raise InputError(f"{card_path}: architecture.{key} must be odd, got {params[key]}")
    if params["lp_window"] % params["lp_output"]:
        raise InputError(f"{card_path}: architecture.lp_output {params['lp_output']} must divide lp_window "
                         f"{params['lp_window']}")
    return card, params


#: Largest window side and number of previous frames a model card may name (the paper: 21 and 45 px,
#: N = 3); a larger card is a damaged one, refused before a network of that size is built.
MAX_WINDOW = 255
MAX_PREVIOUS = 16


def load_models(directory: str | os.PathLike[str]) -> DetectorModels:
    """Load a models directory written by :func:`save_models` (or ``wamival train``).

    Raises
    ------
    FileNotFoundError
        When the directory, its card or a weights file is missing.
    ValueError
        When the card is unreadable, or a weights file does not match the card's architecture
        (missing / unexpected tensors, wrong shapes, non-finite values).
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"models directory {directory} does not exist; train one with "
                                "`wamival train SCENE_DIR --out MODELS_DIR`")
    card, params = read_model_card(directory)
    source = card["architecture"].get("source")
    if source:  # a user's pair: its function builds the networks, _load_into checks the weights first
        option = f"{directory / CARD_FILE} architecture.source"
        dr, lp, _ = build_user_pair(str(source), params, option=option)
    else:

        def build_dr() -> DetectionRefinementNet:
            return DetectionRefinementNet(params["n_previous"], params["dr_window"])

        def build_lp() -> LocationPredictionNet:
            return LocationPredictionNet(params["n_previous"], params["lp_window"], params["lp_output"])

        for build, name in ((build_dr, DR_FILE), (build_lp, LP_FILE)):
            with torch.device("meta"):  # shapes only: nothing is allocated before the weights are checked
                check_weights(directory / name, build())
        dr, lp = build_dr(), build_lp()
    _load_into(dr, directory / DR_FILE)
    _load_into(lp, directory / LP_FILE)
    return DetectorModels(dr, lp, card)


def default_models_dir() -> Path:
    """The directory of the package's default trained pair (``wamival/weights``)."""
    return Path(str(resources.files("wamival") / "weights"))


def load_default_models() -> DetectorModels:
    """The default trained pair shipped with the package (trained by ``wamival train`` on synthetic
    default-preset scenes; see its ``model_card.json``)."""
    return load_models(default_models_dir())
