"""A local Hugging Face transformers VLM (image-text-to-text) as a ``Backend``.

The model directory is loaded once (``AutoProcessor`` + ``AutoModelForImageTextToText``, local
files only: nothing is downloaded), on the GPU when one is present. ``complete`` answers a
batch of queries with one greedy ``generate`` call: each query becomes one user turn (its
images, then its prompt) rendered by the processor's chat template, the batch is left-padded
(new tokens then follow every prompt directly) and only the new tokens are decoded.

The query's JSON schema is not enforced: the model writes free text, and parsing it is the
caller's business (``ofjax.answers``). torch and transformers are imported only when a backend
is built, so ``ofjax`` imports without them.
"""
from __future__ import annotations

import asyncio
import threading
from pathlib import Path

import cv2
import numpy as np

from ofjax.serving.query import BackendError, Query


def _resolve_device(torch, device):
    """The torch device: ``device`` as given, else cuda when available, else cpu."""
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(device)


def _resolve_dtype(torch, dtype, device):
    """The torch dtype of the weights: ``dtype`` (a torch.dtype or a name like "bfloat16"),
    else bfloat16 on a GPU (half the memory of float32) and float32 on a CPU (where half
    precision is slow)."""
    if dtype is None:
        return torch.bfloat16 if device.type == "cuda" else torch.float32
    resolved = getattr(torch, dtype, None) if isinstance(dtype, str) else dtype
    if not isinstance(resolved, torch.dtype):
        raise ValueError(f"dtype must be a torch dtype or its name (e.g. 'bfloat16'), got "
                         f"{dtype!r}")
    return resolved


def _check_model_dir(path: Path) -> None:
    """Raise a clear error unless ``path`` looks like a saved transformers model."""
    if not path.is_dir():
        raise FileNotFoundError(f"HF model path {str(path)!r} is not a directory")
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"HF model path {str(path)!r} has no config.json: not a saved "
                                f"transformers model directory")


def decode_jpeg(data: bytes) -> np.ndarray:
    """RGB uint8 image (H, W, 3) from JPEG bytes; ValueError when they do not decode."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"query image of {len(data)} bytes is not a decodable JPEG")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def chat_messages(query: Query) -> list[dict]:
    """One user turn: an image placeholder per image (in order), then the prompt text."""
    content = [{"type": "image"} for _ in query.images]
    content.append({"type": "text", "text": query.prompt})
    return [{"role": "user", "content": content}]


class HFBackend:
    """A local image-text-to-text model answering a batch of queries per ``generate`` call.

    Attributes:
      name: "hf".
      model: the model directory, as given.
      max_batch: most queries one ``complete`` call takes (bounds the GPU memory of a batch).
      device: torch device the model runs on.
      max_new_tokens: longest answer, in tokens.
    """

    name = "hf"

    def __init__(self, model_path, device=None, dtype=None, max_new_tokens: int = 128,
                 max_batch: int = 8):
        """Load the processor and model from ``model_path`` (local files only).

        Args:
          model_path: directory written by ``save_pretrained`` (config.json, weights,
            processor and tokenizer files, a chat template).
          device: torch device (or its name); None: cuda when available, else cpu.
          dtype: weight dtype (torch.dtype or name); None: bfloat16 on cuda, float32 on cpu.
          max_new_tokens: longest answer, in tokens (>= 1).
          max_batch: most queries per ``complete`` call (>= 1).
        """
        if max_new_tokens < 1 or max_batch < 1:
            raise ValueError(f"max_new_tokens and max_batch must be >= 1, got "
                             f"{max_new_tokens} and {max_batch}")
        path = Path(model_path)
        _check_model_dir(path)
        import torch
        from transformers import AutoModelForImageTextToText, AutoProcessor

        self.model, self.max_batch, self.max_new_tokens = str(model_path), max_batch, max_new_tokens
        self.device = _resolve_device(torch, device)
        self._dtype = _resolve_dtype(torch, dtype, self.device)
        self._processor = AutoProcessor.from_pretrained(path, local_files_only=True)
        tokenizer = self._processor.tokenizer
        # Left padding: every prompt then ends at the last column, where generation appends.
        tokenizer.padding_side = "left"
        if tokenizer.pad_token is None:
            tokenizer.pad_token = tokenizer.eos_token
        self._model = AutoModelForImageTextToText.from_pretrained(
            path, local_files_only=True, dtype=self._dtype).to(self.device).eval()
        # One generate at a time: calls arrive from worker threads, and a model's forward pass
        # and the tokenizer's padding state are not safe to share between threads.
        self._lock = threading.Lock()

    def params(self) -> dict:
        """Generation parameters that change answers (part of the cache key)."""
        return {"max_new_tokens": self.max_new_tokens, "do_sample": False,
                "dtype": str(self._dtype).removeprefix("torch.")}

    async def complete(self, queries: list[Query]) -> list[str]:
        """Answer texts, one per query, in order, from one greedy batched generation.

        Runs in a worker thread, so the event loop keeps serving other tasks meanwhile; a
        cancelled call stops generating after the current token.
        Raises ValueError for more than ``max_batch`` queries or an undecodable image, and
        BackendError("hf_error", retryable=False) when preprocessing or generation fails.
        """
        queries = list(queries)
        if len(queries) > self.max_batch:
            raise ValueError(f"{len(queries)} queries exceed max_batch={self.max_batch}; split "
                             f"the batch before calling complete")
        if not queries:
            return []
        images = [[decode_jpeg(b) for b in q.images] for q in queries]
        # A thread cannot be killed: on cancellation (e.g. the queue's timeout) the flag makes
        # generate stop after its current token, or skip the batch if it has not started.
        cancelled = threading.Event()
        try:
            return await asyncio.to_thread(self._generate, queries, images, cancelled)
        except asyncio.CancelledError:
            cancelled.set()
            raise

    def _generate(self, queries: list[Query], images: list[list[np.ndarray]],
                  cancelled: threading.Event) -> list[str]:
        """Blocking: tokenize, generate greedily and decode the new tokens, under the lock;
        stops early (returning [], which nobody awaits) once ``cancelled`` is set."""
        with self._lock:
            if cancelled.is_set():
                return []
            try:
                inputs = self._inputs(queries, images)
                out = self._model.generate(
                    **inputs, max_new_tokens=self.max_new_tokens, do_sample=False,
                    stopping_criteria=[lambda *_, **__: cancelled.is_set()])
            except Exception as e:  # any model-side failure (OOM, bad template, ...) is ours
                raise BackendError("hf_error", retryable=False,
                                   detail=f"{type(e).__name__}: {e}") from e
            new_tokens = out[:, inputs["input_ids"].shape[1]:]
            return self._processor.batch_decode(new_tokens, skip_special_tokens=True)

    def _inputs(self, queries: list[Query], images: list[list[np.ndarray]]):
        """Left-padded model inputs (input_ids (B, T), attention_mask (B, T), pixel values,
        ...) of the batch, on the model's device, floating tensors in the model's dtype."""
        texts = [self._processor.apply_chat_template(chat_messages(q), tokenize=False,
                                                     add_generation_prompt=True)
                 for q in queries]
        # The template already wrote any BOS; the tokenizer must not add a second one.
        inputs = self._processor(text=texts, images=images if any(images) else None,
                                 padding=True, add_special_tokens=False, return_tensors="pt")
        return inputs.to(self.device, dtype=self._dtype)
