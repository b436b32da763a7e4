"""The ``vlm`` backend: Code-as-World-VL (or any image-text-to-text model) from a local checkpoint.

:class:`VlmPredictor` loads ``AutoProcessor`` and ``AutoModelForImageTextToText`` from a local
checkpoint directory, offline (``local_files_only=True``), decodes greedily, and turns the
model's answer into an :class:`~pss_drake.events.EventPrediction` through
:func:`parse_answer`. Code shipped inside a checkpoint (an ``auto_map`` entry) is refused
unless the caller opts in with ``trust_remote_code=True``.

JSON extraction (:func:`extract_json`) is strict, linear in the answer's length and bounded
(:data:`MAX_ANSWER_CHARS`); an answer is accepted only if it is

* exactly one JSON value, either bare or as the only content of one code fence
  (```` ```json ```` or ```` ``` ````), with nothing but whitespace around it;
* optionally preceded by an *empty* ``<think></think>`` block (what a Qwen chat template
  with thinking disabled leaves); a block with content is rejected;
* free of duplicate keys in any object, of ``NaN`` / ``Infinity`` literals, of numbers that
  overflow to infinity and of integers longer than :data:`MAX_INT_DIGITS` digits.

Prose around the JSON, a second JSON value, trailing text, an unterminated fence: rejected.
The decoded value then goes through :func:`pss_drake.events.parse_prediction`. Any failure,
from loading the model to the schema, is an invalid prediction with a reason.

transformers and torch are imported only when the model is loaded, so the parser (used by the
``replay`` backend) needs neither.

In an episode the backend is the :class:`~pss_drake.diagrams.methods.Vlm` spec of the PSS
methods' occupancy; the paper's benchmark with it is one command (the checkpoint downloaded
beforehand, e.g. with ``hf download MirroS-Lab/Code-as-World-VL-9B --local-dir DIR``)::

    pss-drake benchmark --methods pss --predictor vlm \\
        --checkpoint ~/models/Code-as-World-VL-9B --out out/vlm

and ``pss-drake episode CASE --method pss --predictor vlm --checkpoint DIR`` runs one episode.
"""

from __future__ import annotations

import copy
import functools
import importlib.util
import json
import math
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NoReturn

from pss_drake.events import EventPrediction, SchemaError, parse_prediction
from pss_drake.predictors.base import PredictionRequest, ResponseLog
from pss_drake.predictors.prompts import (
    CHAT_TEMPLATE_KWARGS,
    answer_events,
    answer_ids,
    build_messages,
    n_images,
    query_steps,
    select_frames,
)

SOURCE = "vlm"
DEFAULT_MAX_NEW_TOKENS = 1024
"""New tokens per model call: room for the stack query's answer (about 100 tokens per object)
and the ceiling's interpretation."""
CHECKPOINT_HINT = (
    "download the checkpoint first, e.g. `hf download MirroS-Lab/Code-as-World-VL-9B"
    " --local-dir {path}`, and pass that directory"
)
REMOTE_CODE_FILES = (
    "config.json",
    "processor_config.json",
    "preprocessor_config.json",
    "video_preprocessor_config.json",
    "tokenizer_config.json",
)
"""Checkpoint files whose ``auto_map`` makes transformers import code from the checkpoint."""
SAFE_WEIGHTS = "*.safetensors"
"""The only weights format loaded (``use_safetensors=True``): tensors, no code. A checkpoint
with only pickle-based weights (``*.bin``, ``*.pt``, ``*.pth``, ``*.ckpt``) is refused, since
unpickling can run code from the file."""
PICKLED_WEIGHTS = ("*.bin", "*.pt", "*.pth", "*.ckpt", "*.pkl")

MAX_ANSWER_CHARS = 65_536
"""Longest model answer read, characters (the longest valid answer, six objects with their
hypotheses, is under 20,000); a longer one is invalid without being parsed."""
MAX_INT_DIGITS = 18
"""Longest integer literal read, digits (the schema's numbers are seconds and metres)."""
FENCE = "```"
THINK_OPEN, THINK_CLOSE = "<think>", "</think>"


class CheckpointError(ValueError):
    """A checkpoint directory cannot be used as it is (says what to do)."""


def _reject_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    keys = [key for key, _ in pairs]
    duplicates = sorted({key for key in keys if keys.count(key) > 1})
    if duplicates:
        raise SchemaError(f"duplicate keys {duplicates} in a JSON object")
    return dict(pairs)


def _reject_constant(name: str) -> float:
    raise SchemaError(f"{name} is not a JSON number")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise SchemaError(f"number {text[:40]} overflows")
    return value


def _short_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise SchemaError(f"integer {text[:20]}… has more than {MAX_INT_DIGITS} digits")
    return int(text)


_DECODER = json.JSONDecoder(
    object_pairs_hook=_reject_duplicates,
    parse_constant=_reject_constant,
    parse_float=_finite_float,
    parse_int=_short_int,
)


def _unfence(body: str) -> str:
    """The content of an answer that is one code fence (``body`` starts with one): what lies
    between the opening fence (and its ``json`` tag) and a closing fence that ends the answer;
    SchemaError for an unterminated fence. A linear scan: no regular expression backtracks
    over the answer's whitespace."""
    if len(body) < 2 * len(FENCE) or not body.endswith(FENCE):
        raise SchemaError(
            "the answer must be one JSON value, bare or as the only content of one"
            " ```json fence; found text after the fence or an unterminated fence"
        )
    inner = body[len(FENCE) : -len(FENCE)]
    if inner[:4].lower() == "json":
        inner = inner[4:]
    return inner.strip()


def extract_json(text: str) -> Any:
    """The single JSON value of a model answer (rules in the module docstring).

    Raises SchemaError saying what was wrong.
    """
    if not isinstance(text, str):
        raise SchemaError(f"the answer must be text, got {type(text).__name__}")
    if len(text) > MAX_ANSWER_CHARS:
        raise SchemaError(f"the answer has {len(text)} characters, more than {MAX_ANSWER_CHARS}")
    body = text.strip()
    if body.startswith(THINK_OPEN):
        rest = body[len(THINK_OPEN) :].lstrip()
        if not rest.startswith(THINK_CLOSE):
            raise SchemaError("the answer contains a thinking block (thinking must be disabled)")
        body = rest[len(THINK_CLOSE) :].strip()
    if not body:
        raise SchemaError("the answer is empty")
    if body.startswith(THINK_OPEN):
        raise SchemaError("the answer contains a thinking block (thinking must be disabled)")
    if body.startswith(FENCE):
        body = _unfence(body)
    try:
        value, end = _DECODER.raw_decode(body)
    except json.JSONDecodeError as error:
        raise SchemaError(f"the answer is not JSON: {error}") from error
    except (ValueError, OverflowError, RecursionError) as error:  # digits, nesting depth
        raise SchemaError(f"the answer is not usable JSON: {error}") from error
    rest = body[end:].strip()
    if rest:
        raise SchemaError(
            f"the answer must be exactly one JSON value; found trailing text {rest[:40]!r}"
        )
    return value


def parse_answer(request: PredictionRequest, text: str, *, source: str) -> EventPrediction:
    """The request's prediction from the model's final (structured) answer; never raises."""
    try:
        value = extract_json(text)
        events = answer_events(request, value)
        known, required = answer_ids(request)
        return parse_prediction(
            events, t_k=request.t_k, known_ids=known, source=source, required_ids=required
        )
    except SchemaError as error:
        return EventPrediction.invalid(request.t_k, str(error), source)
    except (ValueError, OverflowError, TypeError, RecursionError) as error:
        return EventPrediction.invalid(request.t_k, f"{type(error).__name__}: {error}", source)


def check_checkpoint(path: Path, *, trust_remote_code: bool = False) -> None:
    """Raise FileNotFoundError or CheckpointError unless ``path`` is a local checkpoint
    directory that can be loaded without running its own code (or the caller opted in) and
    whose weights are safetensors."""
    if not path.exists():
        raise FileNotFoundError(
            f"VLM checkpoint {path} does not exist; {CHECKPOINT_HINT.format(path=path)}"
        )
    if not path.is_dir() or not (path / "config.json").is_file():
        raise FileNotFoundError(
            f"VLM checkpoint {path} is not a checkpoint directory (no config.json); pass the"
            " directory that holds config.json, the weights and the processor files"
        )
    if not any(path.glob(SAFE_WEIGHTS)):
        pickled = sorted(p.name for pattern in PICKLED_WEIGHTS for p in path.glob(pattern))
        found = f" (found {', '.join(pickled)}: pickle-based)" if pickled else ""
        raise CheckpointError(
            f"VLM checkpoint {path} has no safetensors weights{found}; only safetensors are"
            " loaded, since unpickling a .bin or .pt file can run code from it. Convert the"
            " weights with transformers' save_pretrained(safe_serialization=True)"
        )
    if trust_remote_code:
        return
    for name in REMOTE_CODE_FILES:
        file = path / name
        if not file.is_file():
            continue
        try:
            raw = json.loads(file.read_text(encoding="utf-8"))
        except (OSError, ValueError) as error:
            raise CheckpointError(f"VLM checkpoint {path}: cannot read {name}: {error}") from error
        auto_map = raw.get("auto_map") if isinstance(raw, dict) else None
        if auto_map:
            raise CheckpointError(
                f"VLM checkpoint {path} asks to run its own code ({name}: auto_map"
                f" {json.dumps(auto_map)}); VlmPredictor runs only the code installed with"
                " transformers. Read that code, then pass trust_remote_code=True to opt in."
            )


class VlmPredictor:
    """The ``vlm`` backend: the paper's queries to an image-text-to-text model.

    ``checkpoint``: a local checkpoint directory (checked now: a missing one raises
    FileNotFoundError, one that ships code raises CheckpointError unless
    ``trust_remote_code``). The model is loaded on first use (:meth:`load` loads it now and
    raises); a load failure then makes every prediction invalid with its reason.
    ``device``: where the model runs (a torch device; it is loaded, then moved there);
    ``dtype``: ``"auto"`` (the checkpoint's, bf16 for Code-as-World-VL), a torch dtype or
    its name; ``max_new_tokens``: per model call; ``max_time``: wall seconds a model call may
    generate for (None: no limit; generation then stops and the cut answer is invalid);
    ``log``: where every raw response goes; ``log_extra``: items added to every record's
    ``extra`` (e.g. the episode it was asked in, which the ``replay`` backend selects by).
    """

    name = SOURCE

    def __init__(
        self,
        checkpoint: Path | str,
        *,
        device: str = "cpu",
        dtype: Any = "auto",
        max_new_tokens: int = DEFAULT_MAX_NEW_TOKENS,
        max_time: float | None = None,
        trust_remote_code: bool = False,
        log: ResponseLog | None = None,
        log_extra: Mapping[str, Any] | None = None,
    ) -> None:
        self.checkpoint = Path(checkpoint)
        check_checkpoint(self.checkpoint, trust_remote_code=trust_remote_code)
        if max_new_tokens < 1:
            raise ValueError(f"max_new_tokens must be positive, got {max_new_tokens}")
        self.device = device
        self.dtype = dtype
        self.max_new_tokens = int(max_new_tokens)
        if max_time is not None and not (math.isfinite(max_time) and max_time > 0):
            raise ValueError(f"max_time must be finite and positive, got {max_time}")
        self.max_time = max_time
        self.trust_remote_code = bool(trust_remote_code)
        self.log = log
        self.log_extra = dict(log_extra or {})
        self._model: Any = None
        self._processor: Any = None
        self._load_error: str | None = None

    def with_log(
        self, log: ResponseLog | None, extra: Mapping[str, Any] | None = None
    ) -> VlmPredictor:
        """This predictor writing to ``log`` with ``extra`` in every record, sharing this one's
        loaded model and processor (nothing is loaded again)."""
        other = copy.copy(self)
        other.log = log
        other.log_extra = dict(extra or {})
        return other

    @property
    def model(self) -> Any:
        """The loaded model (loads it if needed)."""
        self.load()
        return self._model

    @property
    def processor(self) -> Any:
        """The loaded processor (loads it if needed)."""
        self.load()
        return self._processor

    def load(self) -> None:
        """Load processor and model now (once); raises CheckpointError saying why not."""
        if self._model is not None:
            return
        if self._load_error is not None:
            raise CheckpointError(self._load_error)
        import torch
        from transformers import AutoModelForImageTextToText, AutoProcessor

        options = {"local_files_only": True, "trust_remote_code": self.trust_remote_code}
        try:
            processor = AutoProcessor.from_pretrained(self.checkpoint, **options)
        except Exception as error:
            hint = ""
            if importlib.util.find_spec("torchvision") is None:
                hint = (
                    "; torchvision is not installed, and transformers builds Qwen-VL processors"
                    " (their video processor) only with it: install torchvision"
                )
            self._fail("processor", error, hint)
        try:
            dtype = self.dtype
            if isinstance(dtype, str) and dtype != "auto":
                dtype = getattr(torch, dtype)  # e.g. "bfloat16" -> torch.bfloat16
            model = AutoModelForImageTextToText.from_pretrained(
                self.checkpoint, dtype=dtype, use_safetensors=True, **options
            )
            model.to(self.device).eval()
        except Exception as error:
            self._fail("model", error)
        self._processor, self._model = processor, model

    def _fail(self, part: str, error: Exception, hint: str = "") -> NoReturn:
        self._load_error = (
            f"cannot load VLM checkpoint {self.checkpoint} ({part}): {_describe(error)}{hint}"
        )
        raise CheckpointError(self._load_error) from error

    def generate(self, messages: Sequence[dict], images: Sequence[Any]) -> str:
        """One greedy model call: the chat messages (with ``len(images)`` image entries) to
        the decoded new text, special tokens removed."""
        import torch

        processor, model = self.processor, self.model
        if n_images(messages) != len(images):
            raise ValueError(f"{n_images(messages)} image entries but {len(images)} images")
        prompt = processor.apply_chat_template(
            list(messages), tokenize=False, **CHAT_TEMPLATE_KWARGS
        )
        inputs = processor(text=[prompt], images=list(images) or None, return_tensors="pt")
        inputs = inputs.to(model.device)
        with torch.inference_mode():
            limit = {} if self.max_time is None else {"max_time": float(self.max_time)}
            output = model.generate(
                **inputs, do_sample=False, max_new_tokens=self.max_new_tokens, **limit
            )
        new_tokens = output[:, inputs["input_ids"].shape[1] :]
        return processor.batch_decode(new_tokens, skip_special_tokens=True)[0]

    def predict(self, request: PredictionRequest) -> EventPrediction:
        """Run the request's query (one or two model calls) and parse the final answer.

        Never raises: a load, generation or parse failure is an invalid prediction. Every
        response obtained goes to the log, with the outcome.
        """
        responses: list[str] = []
        started = time.perf_counter()
        try:
            self.load()
            images = [rgb for _, rgb in select_frames(request)]
            for _ in range(query_steps(request.scenario)):
                responses.append(self.generate(build_messages(request, responses), images))
            prediction = parse_answer(request, responses[-1], source=SOURCE)
        except Exception as error:
            step = f" at query step {len(responses) + 1}" if self._model is not None else ""
            prediction = EventPrediction.invalid(
                request.t_k, f"vlm failed{step}: {_describe(error)}", SOURCE
            )
        if self.log is not None:
            self._append_log(request, responses, prediction, time.perf_counter() - started)
        return prediction

    def _append_log(
        self,
        request: PredictionRequest,
        responses: list[str],
        prediction: EventPrediction,
        wall_s: float,
    ) -> None:
        extra = {
            **self.log_extra,
            "checkpoint": str(self.checkpoint),
            "wall_s": round(wall_s, 3),
        }
        try:
            self.log.append(request, responses, source=SOURCE, prediction=prediction, extra=extra)
        except (OSError, ValueError) as error:
            warnings.warn(f"vlm: could not append to {self.log.path}: {error}", stacklevel=3)


def _describe(error: BaseException) -> str:
    text = str(error) or repr(error)
    if isinstance(error, CheckpointError):
        return text
    return f"{type(error).__name__}: {text}"


@functools.lru_cache(maxsize=1)
def loaded_predictor(
    checkpoint: str, device: str = "auto", max_new_tokens: int = DEFAULT_MAX_NEW_TOKENS
) -> VlmPredictor:
    """A :class:`VlmPredictor` of ``checkpoint`` with its model loaded now, kept for this
    process's next call with the same arguments (the episodes of a benchmark share one
    loaded model; loading a 9B checkpoint takes longer than an answer may). ``device``
    ``auto`` is the GPU when torch sees one. Raises FileNotFoundError or CheckpointError
    (:meth:`VlmPredictor.load`); give each episode its own log with
    :meth:`VlmPredictor.with_log`."""
    if device == "auto":
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"
    predictor = VlmPredictor(checkpoint, device=device, max_new_tokens=max_new_tokens)
    predictor.load()
    return predictor
