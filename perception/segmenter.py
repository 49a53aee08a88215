"""The segmenter runtime: an ONNX model run by onnxruntime, its outputs decoded into instance masks.

    seg = Segmenter("my_model.onnx")             # card: my_model.json beside it (see perception.model_card)
    for det in seg.segment(rgb, depth_m):        # rgb uint8 [H, W, 3], depth metres [H, W] (or None)
        det.class_name, det.score, det.mask, det.box   # mask bool [H, W], box (x0, y0, x1, y1) image pixels

Everything is checked at load: the model file, its input against the card, its outputs against the card's
convention (`perception.decoders`), and the card's class count against the output size; errors name the file.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import onnxruntime as ort

from perception.decoders import DECODERS, EXPECTS, Detection, OutputInfo, bind_outputs, check_class_count
from perception.model_card import CONVENTIONS, ModelCard, load_card, preprocess
from qsr_kinematics.errors import QSRKError

__all__ = ["Detection", "Segmenter", "default_model_path", "load_default", "select_providers"]

DEFAULT_MODEL = Path(__file__).parent / "models" / "simkitchen_seg.onnx"

# Preferred order for providers="auto": accelerators first, the CPU last (always present).
_PREFERRED_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "ROCMExecutionProvider",
                        "MIGraphXExecutionProvider", "DmlExecutionProvider", "CoreMLExecutionProvider",
                        "OpenVINOExecutionProvider", "CPUExecutionProvider")


def select_providers(providers, available: list[str] | None = None) -> list:
    """onnxruntime providers for `providers`: None = CPU only; "auto" = the available accelerators in
    preference order, then the CPU; a list (names or (name, options) pairs) is checked against `available`."""
    available = ort.get_available_providers() if available is None else available
    if providers is None:
        return ["CPUExecutionProvider"]
    if isinstance(providers, str) and providers == "auto":
        return [p for p in _PREFERRED_PROVIDERS if p in available]
    if isinstance(providers, str) or not isinstance(providers, (list, tuple)):
        raise QSRKError(f"providers: expected None, 'auto' or a list of onnxruntime providers, "
                        f"got {providers!r}")
    for p in providers:
        name = p[0] if isinstance(p, (list, tuple)) else p
        if name not in available:
            raise QSRKError(f"providers: {name!r} is not available in this onnxruntime; "
                            f"available: {available}")
    return list(providers)


def _session(path: Path, providers: list, threads: int | None) -> ort.InferenceSession:
    if not path.is_file():
        what = "is a folder, not an .onnx file" if path.is_dir() else "not found"
        raise QSRKError(f"{path}: ONNX model {what}")
    opts = ort.SessionOptions()
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise QSRKError(f"threads: expected a positive integer or None, got {threads!r}")
        opts.intra_op_num_threads = threads
    opts.log_severity_level = 3  # errors only: provider fall-back warnings would clutter every CLI run
    try:
        return ort.InferenceSession(str(path), sess_options=opts, providers=providers)
    except Exception as err:  # onnxruntime raises several private types (InvalidProtobuf, Fail, ...)
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise QSRKError(f"{path}: cannot load the ONNX model: {first}") from None


def _dims(shape) -> tuple:
    return tuple(d if isinstance(d, int) else (d or None) for d in (shape or ()))


class Segmenter:
    """An ONNX segmenter and its card. `segment` = preprocess -> onnxruntime -> the card's decoder.

    card: ModelCard, a path to its JSON, or None (= model_path with suffix .json). providers: None = CPU,
    "auto" = best available, or an explicit onnxruntime list. threads: intra-op threads (None = default).
    Pickling sends what it was loaded from, not the session: the receiving process loads the model once and
    reuses it for every later copy (`shared_segmenter`), so per-video tasks in workers can carry it."""

    def __init__(self, model_path, card=None, providers=None, threads=None):
        self.model_path = Path(model_path)
        if card is None:
            card = self.model_path.with_suffix(".json")
        self.card: ModelCard = card if isinstance(card, ModelCard) else load_card(card)
        self._recipe = (str(self.model_path), self.card, providers, threads)
        if self.card.convention not in CONVENTIONS:
            raise QSRKError(f"{self.card.source}: convention: expected one of {list(CONVENTIONS)}, "
                            f"got {self.card.convention!r}")
        self.session = _session(self.model_path, select_providers(providers), threads)
        self.input_name = self._check_input()
        self.outputs = [OutputInfo(o.name, _dims(o.shape), o.type) for o in self.session.get_outputs()]
        self.roles = self._bind()
        by_name = {o.name: o.shape for o in self.outputs}
        shapes = {role: by_name[name] for role, name in self.roles.items()}
        check_class_count(self.card, shapes, str(self.model_path))
        self._decode = DECODERS[self.card.convention]

    @property
    def providers(self) -> list[str]:
        """The providers the session actually runs on (onnxruntime drops unusable ones)."""
        return self.session.get_providers()

    def _check_input(self) -> str:
        """The card's input against the model's: name, element type, rank (layout), channels, size."""
        inputs = self.session.get_inputs()
        spec, src, model = self.card.input, self.card.source, self.model_path
        names = [i.name for i in inputs]
        if spec.name is not None and spec.name not in names:
            raise QSRKError(f"{src}: input.name: the model {model} has inputs {names}, not {spec.name!r}")
        inp = inputs[names.index(spec.name)] if spec.name is not None else inputs[0]
        if inp.type != "tensor(float)":
            raise QSRKError(f"{model}: input {inp.name!r}: expected a float32 tensor, got {inp.type}")
        shape = _dims(inp.shape)
        want = (len(spec.channels), spec.height, spec.width)
        rank = 4 if spec.layout == "NCHW" else 3
        if len(shape) != rank:
            raise QSRKError(f"{src}: input.layout: {spec.layout} needs a rank-{rank} input, the model "
                            f"{model} has {inp.name!r} {list(shape)}")
        fields = ("channels (count)", "height", "width")
        for field_name, got, exp in zip(fields, shape[-3:], want, strict=True):
            if isinstance(got, int) and got != exp:
                raise QSRKError(f"{src}: input.{field_name}: the card says {exp}, the model {model} expects "
                                f"{got} (input {inp.name!r} {list(shape)})")
        return inp.name

    def _bind(self) -> dict[str, str]:
        """The card's convention against the model's outputs; a mismatch lists what was found and expected."""
        roles = bind_outputs(self.card.convention, self.outputs)
        if roles is not None:
            return roles
        found = "; ".join(str(o) for o in self.outputs)
        fits = [c for c in CONVENTIONS if bind_outputs(c, self.outputs) is not None]
        hint = (f" They fit the {' / '.join(fits)} convention: fix 'convention' in the card "
                f"{self.card.source}." if fits else " They match none of the conventions.")
        expected = "; ".join(f"{c}: {e}" for c, e in EXPECTS.items())
        raise QSRKError(f"{self.model_path}: outputs [{found}] do not match the card's convention "
                        f"{self.card.convention!r}.{hint} Expected - {expected}")

    def raw(self, rgb: np.ndarray, depth_m: np.ndarray | None = None, source: str = "frame") -> dict:
        """The model's raw outputs {output name: array} for one frame (for debugging a card)."""
        x, _ = preprocess(self.card, rgb, depth_m, source=source)
        names = [o.name for o in self.outputs]
        return dict(zip(names, self.session.run(names, {self.input_name: x}), strict=True))

    def segment(self, rgb: np.ndarray, depth_m: np.ndarray | None = None,
                source: str = "frame") -> list[Detection]:
        """Instances in one frame, best score first. rgb uint8 [H, W, 3]; depth_m [H, W] metres or None;
        `source` names the frame (e.g. its file) in error messages."""
        x, resized = preprocess(self.card, rgb, depth_m, source=source)
        names = list(self.roles.values())
        arrays = self.session.run(names, {self.input_name: x})
        outputs = dict(zip(self.roles.keys(), arrays, strict=True))
        return self._decode(outputs, self.card, resized, model=str(self.model_path))

    def __reduce__(self):
        return shared_segmenter, self._recipe

    def __repr__(self) -> str:
        return (f"Segmenter({str(self.model_path)!r}, convention={self.card.convention!r}, "
                f"classes={len(self.card.classes)}, providers={self.providers})")


_LOADED: dict[str, Segmenter] = {}
_LOADING = threading.Lock()  # Dask threads of one worker may unpickle the same segmenter at once


def shared_segmenter(model_path, card=None, providers=None, threads=None) -> Segmenter:
    """The Segmenter of these arguments, loaded once per process (what an unpickled Segmenter becomes)."""
    key = repr((str(model_path), card, providers, threads))
    with _LOADING:
        if key not in _LOADED:
            _LOADED[key] = Segmenter(model_path, card, providers, threads)
        return _LOADED[key]


def default_model_path(must_exist: bool = True) -> Path:
    """perception/models/simkitchen_seg.onnx, the model trained on SimKitchen (perception/train.py).

    Raises QSRKError when it is not there (unless must_exist=False)."""
    if must_exist and not DEFAULT_MODEL.is_file():
        raise QSRKError(f"{DEFAULT_MODEL}: the default segmenter is not there (not trained/exported yet?); "
                        f"pass your own model (--model MODEL.onnx with its MODEL.json card)")
    return DEFAULT_MODEL


def load_default(**kw) -> Segmenter:
    """The default SimKitchen segmenter; keyword arguments as `Segmenter` (providers, threads)."""
    return Segmenter(default_model_path(), **kw)
