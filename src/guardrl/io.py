"""Small file helpers shared by every stage: atomic writes, run folders, seeding.

Every artifact guardrl writes goes through :func:`atomic_write_bytes` or
:func:`atomic_dir`, so an interrupted run never leaves a half-written file where a good
one used to be.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import random
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically."""
    text = json.dumps(to_jsonable(obj), indent=2, sort_keys=False) + "\n"
    atomic_write_bytes(Path(path), text.encode())


@contextlib.contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Build a directory in a temporary sibling and move it to ``path`` on success.

    An existing ``path`` is replaced only once the new one is complete; on any error
    the temporary directory is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def to_jsonable(obj: Any) -> Any:
    """Convert dataclasses, paths and numpy values into plain JSON types."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def write_run_record(run_dir: Path, config: Any, name: str = "config.json") -> None:
    """Store the resolved config and the exact command line in ``run_dir``."""
    run_dir = Path(run_dir)
    atomic_write_json(run_dir / name, config)
    command = " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])
    atomic_write_bytes(run_dir / "command.txt", (command + "\n").encode())


def seed_everything(seed: int) -> np.random.Generator:
    """Seed python, numpy and torch; return a fresh numpy generator for the caller."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - seeds libraries that use the legacy RNG
    try:
        import torch

        torch.manual_seed(seed)
    except ImportError:  # pragma: no cover - torch is a hard dependency
        pass
    return np.random.default_rng(seed)


def check_finite(name: str, array: np.ndarray, shape: tuple[int, ...] | None = None) -> None:
    """Raise :class:`InvalidInputError` if ``array`` has NaN/inf or the wrong shape."""
    from guardrl.errors import InvalidInputError

    arr = np.asarray(array)
    if shape is not None and arr.shape != shape:
        raise InvalidInputError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise InvalidInputError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[:3].tolist()
        raise InvalidInputError(f"{name}: expected finite values, got NaN/inf at {bad}")


def rng_state(rng: np.random.Generator) -> dict[str, Any]:
    """A numpy PCG64 generator's state as checkpoint-safe plain types (big ints as str)."""
    state = rng.bit_generator.state
    inner = state["state"]
    return {"bit_generator": state["bit_generator"], "state": str(inner["state"]),
            "inc": str(inner["inc"]), "has_uint32": state["has_uint32"],
            "uinteger": state["uinteger"]}


def rng_from_state(saved: dict[str, Any]) -> np.random.Generator:
    """Rebuild the generator saved by :func:`rng_state`."""
    rng = np.random.default_rng()
    rng.bit_generator.state = {
        "bit_generator": saved["bit_generator"],
        "state": {"state": int(saved["state"]), "inc": int(saved["inc"])},
        "has_uint32": saved["has_uint32"], "uinteger": saved["uinteger"],
    }
    return rng


def atomic_torch_save(path: Path, payload: Any) -> None:
    """``torch.save`` of ``payload`` through :func:`atomic_write_bytes` (keep payloads to
    tensors and plain types, so they load with ``torch.load(..., weights_only=True)``)."""
    import io

    import torch

    buffer = io.BytesIO()
    torch.save(payload, buffer)
    atomic_write_bytes(Path(path), buffer.getvalue())


def load_checkpoint(path: Path, what: str, expected_format: str | None = None,
                    hint: str = "") -> dict[str, Any]:
    """The payload of a torch checkpoint written by :func:`atomic_torch_save`.

    Loads with ``weights_only=True`` (nothing is unpickled). ``what`` names the checkpoint
    in the errors (``"online checkpoint"``); with ``expected_format`` the payload's
    ``"format"`` key must equal it. Raises :class:`~guardrl.errors.ArtifactError` for a
    missing file (followed by ``hint``, e.g. the command that makes it), an unreadable or
    truncated one, and a foreign one.
    """
    import torch

    from guardrl.errors import ArtifactError

    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"no {what} at {path}{'; ' + hint if hint else ''}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a bad file
        raise ArtifactError(f"{path} is not a readable {what} (truncated or not a torch "
                            f"file): {exc}") from exc
    if not isinstance(payload, dict):
        raise ArtifactError(f"{path} is not a guardrl {what}: found a "
                            f"{type(payload).__name__}, expected a dict")
    if expected_format is not None and payload.get("format") != expected_format:
        raise ArtifactError(f"{path} is not a guardrl {what}: format "
                            f"{payload.get('format')!r}, expected {expected_format!r}")
    return payload
