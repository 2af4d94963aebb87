"""Saving and loading the trained pair of CNNs: safetensors weights and a JSON model card.

A models directory holds ``dr.safetensors`` (N_dr), ``lp.safetensors`` (N_lp) and ``model_card.json``
(architecture parameters, training data, validation figures, package version). Weights are stored as
float16 (the N_lp has ~8 M parameters: ~16 MB) and loaded into float32 networks. Loading never unpickles
anything: safetensors holds raw tensors only, and every tensor's name and shape is checked against the
architecture named by the card, so a missing or mismatched file is a clear ``ValueError`` /
``FileNotFoundError``, not an error deep inside PyTorch.

The package's default pair lives in ``wamival/weights/`` (see :func:`load_default_models`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from wamival.config import CNNConfig
from wamival.detect.cnn import DetectionRefinementNet, LocationPredictionNet
from wamival.io import atomic_path, write_json_atomic

DR_FILE = "dr.safetensors"
LP_FILE = "lp.safetensors"
CARD_FILE = "model_card.json"


@dataclass(frozen=True, eq=False)
class DetectorModels:
    """The trained N_dr and N_lp (in eval mode) with their model card.

    ``inference`` holds the copies prepared for fast inference, one per (precision, device), built on
    first use by :func:`wamival.detect.inference.inference_nets`.
    """

    dr: DetectionRefinementNet
    lp: LocationPredictionNet
    card: dict[str, Any]
    inference: dict[tuple[str, str], Any] = field(default_factory=dict, repr=False)

    @property
    def n_previous(self) -> int:
        """N, the number of previous aligned frames in each window."""
        return self.dr.n_previous


#: The architecture parameters a card records, a loader reads and the ``cnn`` section must match.
ARCHITECTURE_KEYS = ("n_previous", "dr_window", "lp_window", "lp_output")


def architecture(dr: DetectionRefinementNet, lp: LocationPredictionNet) -> dict[str, int]:
    """The architecture parameters a card records and a loader checks."""
    return {"n_previous": dr.n_previous, "dr_window": dr.window, "lp_window": lp.window,
            "lp_output": lp.output}


def check_models_match(models: DetectorModels, cnn: CNNConfig, *, context: str = "") -> None:
    """Raise ValueError, prefixed with ``context``, when the networks' architecture is not the one the
    configuration's ``cnn`` section asks for (N previous frames, window sizes, heat-map side)."""
    got = architecture(models.dr, models.lp)
    want = {key: getattr(cnn, key) for key in ARCHITECTURE_KEYS}
    if got != want:
        raise ValueError(f"{context}the models were trained for {got} but the configuration asks for {want}; "
                         "set the cnn section to match or train new models")


def save_models(directory: str | os.PathLike[str], dr: DetectionRefinementNet, lp: LocationPredictionNet,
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
    card["architecture"] = architecture(dr, lp)
    write_json_atomic(directory / CARD_FILE, card)
    return directory


def _load_into(net: torch.nn.Module, path: Path) -> None:
    if not path.is_file():
        raise FileNotFoundError(f"weights file {path} is missing; train models with `wamival train` or "
                                "point --models at a directory holding dr.safetensors and lp.safetensors")
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise ValueError(f"{path} is not a readable safetensors file ({exc}); re-train or re-copy "
                         "it") from None
    expected = net.state_dict()
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise ValueError(f"{path} does not match the {type(net).__name__} architecture: missing "
                         f"{missing[:4] or 'none'}, unexpected {extra[:4] or 'none'}; it was written for "
                         "another network")
    for key, ref in expected.items():
        if tuple(tensors[key].shape) != tuple(ref.shape):
            raise ValueError(f"{path}: tensor {key} has shape {tuple(tensors[key].shape)} but the "
                             f"architecture in model_card.json needs {tuple(ref.shape)}; the card and "
                             "weights disagree")
        if not torch.all(torch.isfinite(tensors[key].float())):
            raise ValueError(f"{path}: tensor {key} holds NaN or infinity; re-train the models")
    net.load_state_dict({k: v.to(expected[k].dtype) for k, v in tensors.items()})
    net.eval()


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
    card_path = directory / CARD_FILE
    if not card_path.is_file():
        raise FileNotFoundError(f"{card_path} is missing; a models directory needs {CARD_FILE}, "
                                f"{DR_FILE} and {LP_FILE} (as written by `wamival train`)")
    try:
        card = json.loads(card_path.read_text(encoding="utf-8"))
        arch = card["architecture"]
        params = {k: int(arch[k]) for k in ARCHITECTURE_KEYS}
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{card_path} is not a valid model card (needs architecture.n_previous, dr_window, "
                         f"lp_window, lp_output): {exc!r}") from None
    dr = DetectionRefinementNet(params["n_previous"], params["dr_window"])
    lp = LocationPredictionNet(params["n_previous"], params["lp_window"], params["lp_output"])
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
