"""The guard bundle: one file that holds a trained guardrail and rebuilds it for inference.

A bundle is a zip archive (``.guardrl``) of a JSON header and ``.npy`` arrays, readable
with any zip library and numpy, and never unpickled:

``guardrl-bundle.json`` (always the first member)
    ``format`` (``"guardrl.bundle"``), ``format_version``, the ``guardrl_version`` that wrote
    it, the :class:`GuardConfig` (Table B.3 thresholds and search settings), the
    :class:`FeatureSpec` (feature names and size, action size and box, the task it was
    trained on), a description of each network, a sha256 per array and the provenance
    (source files, commands, git commit).
``critic/``, ``reference/``, ``recovery/``
    The float32 weights the guard decides with: the current critic's twin Q networks
    (Eqs. 4.6-4.7), the reference critic of the emergency test (Eq. 4.13) when it is a
    separate network, and the Recovery Actor (Eq. 4.22).

:func:`export_bundle` writes the numpy copies a :class:`~guardrl.runtime.guard.Guardrail` decides
with, so :func:`load` rebuilds a guard that takes the same decisions as a freshly built
guard from the same networks, bit for bit (same tiers, same actions, same candidate draws
from ``GuardConfig.seed``). Of guardrl, loading imports only this module,
:mod:`guardrl.runtime.guard`, :mod:`guardrl.io` and :mod:`guardrl.errors`: none of the training code
(critic and Recovery trainers and losses, online learning, data collection, the pipeline,
the CLI), and not torch; ``tests/test_bundle.py`` checks it in a fresh interpreter. Bad
files raise the specific errors of :mod:`guardrl.errors`:
:class:`~guardrl.errors.BundleTruncatedError`, :class:`~guardrl.errors.NotABundleError`,
:class:`~guardrl.errors.BundleVersionError`; a guard used with a task or env whose features
or action box differ raises :class:`~guardrl.errors.SpecMismatchError`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from guardrl._version import __version__
from guardrl.errors import (
    ArtifactError,
    BundleError,
    BundleTruncatedError,
    BundleVersionError,
    ConfigError,
    InvalidInputError,
    NotABundleError,
    SpecMismatchError,
)
from guardrl.io import atomic_write_bytes, to_jsonable
from guardrl.runtime.config import GuardConfig
from guardrl.runtime.guard import Guardrail
from guardrl.runtime.networks import NumpyRecovery, NumpyTwinCritic

if TYPE_CHECKING:
    from guardrl.tasks.base import Task

__all__ = [
    "BOX_MATCH_TOLERANCE",
    "DEMO_BUNDLE",
    "FORMAT",
    "FORMAT_VERSION",
    "HEADER",
    "SUFFIX",
    "Bundle",
    "BundledGuardrail",
    "FeatureSpec",
    "export_bundle",
    "load",
    "read_bundle",
]

FORMAT = "guardrl.bundle"
"""The ``format`` name in every bundle header."""
FORMAT_VERSION = 1
"""The bundle layout this guardrl writes and reads."""
HEADER = "guardrl-bundle.json"
"""Name of the header member, always the first member of the archive."""
SUFFIX = ".guardrl"
"""Conventional file suffix of a bundle."""
BOX_MATCH_TOLERANCE = 1e-6
"""How far (per coordinate) an env's action box may differ from the bundle's."""

DEMO_BUNDLE = (Path(__file__).resolve().parents[1] / "artifacts" / "pointmaze-medium"
               / "guard.guardrl")
"""The committed PointMaze Medium guard bundle (in a source checkout), made by
``guardrl export pointmaze-medium --run-dir artifacts/pointmaze-medium``."""

_UNBOUNDED_OK = ("recovery/low", "recovery/high")
_ZIP_MAGIC = b"PK\x03\x04"
_FIXED_TIME = (1980, 1, 1, 0, 0, 0)  # fixed member times: the same guard gives the same bytes


# --------------------------------------------------------------------------------------
# Feature spec
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FeatureSpec:
    """What a guard expects to be fed: the safety features φ(s) and the action box.

    A guard can be used with any task whose :attr:`~guardrl.tasks.base.Task.feature_names`
    are the same (e.g. a Medium-trained guard on the Large maze, Sec. 5.1.2); ``task`` only
    records where it was trained.
    """

    task: str
    """The task the guard was trained on (e.g. ``pointmaze-medium``)."""
    feature_names: tuple[str, ...]
    """Names of the components of φ(s), in order (Appendix A)."""
    action_low: tuple[float, ...]
    """Lower corner of the action box."""
    action_high: tuple[float, ...]
    """Upper corner of the action box."""

    @property
    def feature_dim(self) -> int:
        """Size F of φ(s)."""
        return len(self.feature_names)

    @property
    def action_dim(self) -> int:
        """Size A of the action."""
        return len(self.action_low)

    @classmethod
    def from_task(
        cls, task: Task, action_low: Sequence[float] | np.ndarray,
        action_high: Sequence[float] | np.ndarray,
    ) -> FeatureSpec:
        """The spec of ``task``'s features with the action box ``[action_low, action_high]``."""
        return cls(
            task=str(task.name),
            feature_names=tuple(str(n) for n in task.feature_names),
            action_low=tuple(float(v) for v in np.asarray(action_low).reshape(-1)),
            action_high=tuple(float(v) for v in np.asarray(action_high).reshape(-1)),
        )

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON form (with the redundant sizes, for readers outside Python)."""
        return {
            "task": self.task,
            "feature_names": list(self.feature_names),
            "feature_dim": self.feature_dim,
            "action_dim": self.action_dim,
            "action_low": list(self.action_low),
            "action_high": list(self.action_high),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FeatureSpec:
        """Inverse of :meth:`as_dict`; raises :class:`BundleError` when it is inconsistent."""
        try:
            spec = cls(
                task=str(data["task"]),
                feature_names=tuple(str(n) for n in data["feature_names"]),
                action_low=tuple(float(v) for v in data["action_low"]),
                action_high=tuple(float(v) for v in data["action_high"]),
            )
            sizes = (int(data["feature_dim"]), int(data["action_dim"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise BundleError(f"feature spec: expected the keys of FeatureSpec.as_dict, "
                              f"got {sorted(map(str, data))} ({type(exc).__name__}: {exc})"
                              ) from exc
        if sizes != (spec.feature_dim, spec.action_dim) or len(spec.action_high) != sizes[1]:
            raise BundleError(
                f"feature spec: expected feature_dim {spec.feature_dim} and action_dim "
                f"{spec.action_dim} (from the names and the box), got {sizes}"
            )
        return spec

    def check_task(self, task: Task) -> None:
        """Raise :class:`SpecMismatchError` unless ``task`` computes the features this guard
        was trained on (same names, same order)."""
        names = tuple(task.feature_names)
        if names != self.feature_names:
            raise SpecMismatchError(
                f"feature spec: the guard (trained on {self.task!r}) expects "
                f"{self.feature_dim} features {list(self.feature_names)}, but task "
                f"{task.name!r} computes {len(names)} features {list(names)}"
            )

    def check_action_box(
        self, low: Sequence[float] | np.ndarray, high: Sequence[float] | np.ndarray,
        what: str = "action box",
    ) -> None:
        """Raise :class:`SpecMismatchError` unless ``[low, high]`` is this spec's action box
        (within :data:`BOX_MATCH_TOLERANCE`)."""
        lo = np.asarray(low, dtype=np.float64).reshape(-1)
        hi = np.asarray(high, dtype=np.float64).reshape(-1)
        want_lo, want_hi = np.asarray(self.action_low), np.asarray(self.action_high)
        if lo.shape != want_lo.shape or hi.shape != want_hi.shape:
            raise SpecMismatchError(
                f"{what}: the guard (trained on {self.task!r}) expects a {self.action_dim}-D "
                f"action, got low {lo.tolist()} and high {hi.tolist()}"
            )
        if not (np.allclose(lo, want_lo, rtol=0, atol=BOX_MATCH_TOLERANCE)
                and np.allclose(hi, want_hi, rtol=0, atol=BOX_MATCH_TOLERANCE)):
            raise SpecMismatchError(
                f"{what}: the guard (trained on {self.task!r}) expects the action box "
                f"[{want_lo.tolist()}, {want_hi.tolist()}], got [{lo.tolist()}, {hi.tolist()}]"
            )


# --------------------------------------------------------------------------------------
# The loaded guard
# --------------------------------------------------------------------------------------


class BundledGuardrail(Guardrail):
    """A :class:`~guardrl.runtime.guard.Guardrail` rebuilt from a bundle; it decides exactly like
    one, and also knows its :attr:`feature_spec` and where it came from (:attr:`bundle`)."""

    feature_spec: FeatureSpec
    """Features and action box the guard expects (checked by :class:`GuardedEnv`)."""
    bundle: dict[str, Any]
    """The bundle header: format version, guardrl version, provenance."""


@dataclass(frozen=True)
class Bundle:
    """The decoded contents of a bundle file (see :func:`read_bundle`)."""

    spec: FeatureSpec
    config: GuardConfig
    critic: tuple[list[np.ndarray], list[np.ndarray]]
    """Twin Q weights (2, out, in) and biases (2, out), per layer."""
    reference: tuple[list[np.ndarray], list[np.ndarray]] | None
    """The reference critic's twin, or None when the guard uses its current critic."""
    recovery: dict[str, Any] | None
    """Recovery Actor: ``weights`` (out, in), ``biases``, ``scale``, ``low``, ``high``."""
    header: dict[str, Any]

    def guard(self, max_batch: int = 256) -> BundledGuardrail:
        """Build the guard (fresh candidate generator from ``config.seed``, no lock held)."""
        f, a = self.spec.feature_dim, self.spec.action_dim
        try:
            critic = NumpyTwinCritic(*self.critic, f, a, capacity=max_batch)
            reference = (None if self.reference is None
                         else NumpyTwinCritic(*self.reference, f, a, capacity=max_batch))
            recovery = None
            if self.recovery is not None:
                r = self.recovery
                recovery = NumpyRecovery(r["weights"], r["biases"], r["scale"], r["low"],
                                         r["high"], capacity=max_batch)
            guard = BundledGuardrail(critic, self.config, self.spec.action_low,
                                     self.spec.action_high, recovery=recovery,
                                     reference=reference, max_batch=max_batch)
        except (InvalidInputError, ConfigError) as exc:
            raise BundleError(f"bundle networks do not fit its feature spec "
                              f"(F={f}, A={a}): {exc}") from exc
        if guard.feature_dim != f or guard.action_dim != a:
            raise BundleError(f"bundle critic: expected (F, A) = ({f}, {a}), got "
                              f"({guard.feature_dim}, {guard.action_dim})")
        guard.feature_spec = self.spec
        guard.bundle = self.header
        return guard


# --------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------


def _sha256(arr: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(arr).tobytes()).hexdigest()


def _npy_bytes(arr: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, np.ascontiguousarray(arr), allow_pickle=False)
    return buffer.getvalue()


def export_bundle(
    path: Path | str,
    guard: Guardrail,
    task: Task | FeatureSpec,
    provenance: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``guard`` as one bundle file at ``path`` (atomically, via :mod:`guardrl.io`).

    ``task`` is the adapter the guard was trained with (its name and feature names go into
    the :class:`FeatureSpec`, with the guard's action box) or a ready spec. ``provenance``
    (source files, commands, git commit) is stored as given. Returns ``path``.
    """
    if not isinstance(guard, Guardrail):
        raise InvalidInputError(f"export_bundle: expected a Guardrail, got {type(guard).__name__}")
    spec = (task if isinstance(task, FeatureSpec)
            else FeatureSpec.from_task(task, guard.action_low, guard.action_high))
    if spec.feature_dim != guard.feature_dim:
        raise SpecMismatchError(
            f"export_bundle: the guard reads {guard.feature_dim} features, but task "
            f"{spec.task!r} names {spec.feature_dim}: {list(spec.feature_names)}"
        )
    spec.check_action_box(guard.action_low, guard.action_high, "export_bundle: guard action box")
    arrays: dict[str, np.ndarray] = {}
    networks: dict[str, Any] = {}

    def add_twin(name: str, twin: NumpyTwinCritic) -> None:
        weights, biases = twin.weights()
        for l, (w, b) in enumerate(zip(weights, biases, strict=True)):
            arrays[f"{name}/layer{l}.weight"] = w
            arrays[f"{name}/layer{l}.bias"] = b
        networks[name] = {"kind": "twin_q", "layers": len(weights),
                          "shapes": [list(w.shape[1:]) for w in weights]}

    add_twin("critic", guard.critic)
    if guard.reference is not guard.critic:
        add_twin("reference", guard.reference)
    if guard.recovery is not None:
        rec = guard.recovery.weights()
        for l, (w, b) in enumerate(zip(rec["weights"], rec["biases"], strict=True)):
            arrays[f"recovery/layer{l}.weight"] = w
            arrays[f"recovery/layer{l}.bias"] = b
        arrays["recovery/low"] = rec["low"]
        arrays["recovery/high"] = rec["high"]
        networks["recovery"] = {"kind": "residual_tanh_actor", "layers": len(rec["weights"]),
                                "scale": rec["scale"],
                                "shapes": [list(w.shape) for w in rec["weights"]]}
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "guardrl_version": __version__,
        "guard_config": dataclasses.asdict(guard.config),
        "feature_spec": spec.as_dict(),
        "networks": networks,
        "arrays": {name: {"shape": list(a.shape), "dtype": str(a.dtype), "sha256": _sha256(a)}
                   for name, a in arrays.items()},
        "provenance": to_jsonable(dict(provenance or {})),
    }
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
        archive.writestr(zipfile.ZipInfo(HEADER, _FIXED_TIME),
                         json.dumps(header, indent=2, allow_nan=False) + "\n")
        for name, arr in arrays.items():
            archive.writestr(zipfile.ZipInfo(f"{name}.npy", _FIXED_TIME), _npy_bytes(arr))
    path = Path(path)
    atomic_write_bytes(path, buffer.getvalue())
    return path


# --------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------


def _first_member_name(head: bytes) -> str | None:
    """Name of the first local file header of a zip, or None if ``head`` is not one."""
    if not head.startswith(_ZIP_MAGIC):
        return None
    if len(head) < 30:
        return ""
    n = int.from_bytes(head[26:28], "little")
    return head[30 : 30 + n].decode("utf-8", "replace")


def _describe(head: bytes) -> str:
    """A short, human description of what a foreign file's first bytes look like."""
    if not head:
        return "an empty file"
    if head.startswith(b"\x80") or head[:1] in (b"{", b"["):
        kind = "a pickle" if head.startswith(b"\x80") else "a JSON/text file"
        return f"{kind} (first bytes {head[:8]!r})"
    return f"first bytes {head[:8]!r}"


def read_bundle(path: str | os.PathLike[str]) -> Bundle:
    """Read and validate a bundle file; see :func:`load` for the errors it raises."""
    path = Path(path)
    if not path.exists():
        raise ArtifactError(f"no guard bundle at {path}; write one with `guardrl export TASK`")
    if not path.is_file():
        raise BundleError(f"guard bundle {path} is not a file")
    data = path.read_bytes()
    first = _first_member_name(data[:400])
    if first is None:
        raise NotABundleError(
            f"{path} is not a guardrl bundle: expected a zip archive whose first member is "
            f"{HEADER!r}, got {_describe(data[:16])} ({len(data)} bytes)"
        )
    if first == "" or (HEADER.startswith(first) and first != HEADER):
        raise BundleTruncatedError(
            f"guard bundle {path} is truncated: {len(data)} bytes, it ends inside the first "
            "zip header; export it again with `guardrl export TASK`"
        )
    if first != HEADER:
        hint = " (a torch checkpoint?)" if first.endswith("data.pkl") else ""
        raise NotABundleError(
            f"{path} is not a guardrl bundle: expected a zip archive whose first member is "
            f"{HEADER!r}, got a zip archive whose first member is {first!r}{hint}"
        )
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as exc:
        raise BundleTruncatedError(
            f"guard bundle {path} is truncated: it starts like a bundle but its zip directory "
            f"is missing or damaged ({len(data)} bytes; {exc}); export it again with "
            "`guardrl export TASK`"
        ) from exc
    with archive:
        header = _read_header(path, archive)
        spec = FeatureSpec.from_dict(header["feature_spec"])
        writer = str(header.get("guardrl_version", "?"))
        config = _guard_config(path, header["guard_config"], writer)
        arrays = _read_arrays(path, archive, header)
    networks = header.get("networks", {})
    if not isinstance(networks, dict) or "critic" not in networks:
        raise BundleError(f"guard bundle {path}: expected a 'critic' network in the header, "
                          f"got {sorted(networks) if isinstance(networks, dict) else networks!r}")

    def field(name: str, key: str) -> Any:
        try:
            return networks[name][key]
        except (KeyError, TypeError) as exc:
            raise BundleError(f"guard bundle {path}: expected network {name!r} with a "
                              f"{key!r} entry in the header, got {networks[name]!r}") from exc

    def layers(name: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
        n = int(field(name, "layers"))
        try:
            return ([arrays[f"{name}/layer{l}.weight"] for l in range(n)],
                    [arrays[f"{name}/layer{l}.bias"] for l in range(n)])
        except KeyError as exc:
            raise BundleError(f"guard bundle {path}: network {name!r} expects {n} layers, "
                              f"array {exc.args[0]!r} is missing") from exc

    recovery = None
    if "recovery" in networks:
        weights, biases = layers("recovery")
        recovery = {"weights": weights, "biases": biases,
                    "scale": float(field("recovery", "scale")),
                    "low": arrays.get("recovery/low"), "high": arrays.get("recovery/high")}
    return Bundle(spec=spec, config=config, critic=layers("critic"),
                  reference=layers("reference") if "reference" in networks else None,
                  recovery=recovery, header=header)


def _read_header(path: Path, archive: zipfile.ZipFile) -> dict[str, Any]:
    try:
        raw = archive.read(HEADER)
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise BundleTruncatedError(f"guard bundle {path}: its header is damaged ({exc})") from exc
    try:
        header = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise NotABundleError(f"{path} is not a guardrl bundle: its {HEADER!r} is not JSON "
                              f"({exc})") from exc
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        found = header.get("format") if isinstance(header, dict) else type(header).__name__
        raise NotABundleError(f"{path} is not a guardrl bundle: expected format {FORMAT!r}, "
                              f"got {found!r}")
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise BundleVersionError(
            f"guard bundle {path}: expected format version {FORMAT_VERSION} (what guardrl "
            f"{__version__} reads), got {version!r} (written by guardrl "
            f"{header.get('guardrl_version', '?')}); export it again with this guardrl"
        )
    for key in ("guard_config", "feature_spec", "arrays", "networks"):
        if not isinstance(header.get(key), dict):
            raise BundleError(f"guard bundle {path}: expected a {key!r} object in the header, "
                              f"got {type(header.get(key)).__name__}")
    return header


def _guard_config(path: Path, data: dict[str, Any], writer: str) -> GuardConfig:
    known = {f.name for f in dataclasses.fields(GuardConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise BundleVersionError(
            f"guard bundle {path}: its GuardConfig has fields this guardrl ({__version__}) "
            f"does not know: {unknown} (written by guardrl {writer})"
        )
    try:
        return GuardConfig(**data)
    except (ConfigError, TypeError) as exc:
        raise BundleError(f"guard bundle {path}: invalid GuardConfig: {exc}") from exc


def _read_arrays(path: Path, archive: zipfile.ZipFile,
                 header: dict[str, Any]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name, meta in header["arrays"].items():
        try:
            raw = archive.read(f"{name}.npy")
        except KeyError as exc:
            raise BundleError(f"guard bundle {path}: array {name!r} listed in the header is "
                              "missing from the archive") from exc
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise BundleTruncatedError(
                f"guard bundle {path}: array {name!r} is damaged ({exc}); export it again"
            ) from exc
        try:
            arr = np.lib.format.read_array(io.BytesIO(raw), allow_pickle=False)
        except ValueError as exc:
            raise BundleError(f"guard bundle {path}: array {name!r} is not a plain npy "
                              f"array ({exc})") from exc
        want = (list(meta.get("shape", [])), str(meta.get("dtype")))
        if (list(arr.shape), str(arr.dtype)) != want or _sha256(arr) != meta.get("sha256"):
            raise BundleTruncatedError(
                f"guard bundle {path}: array {name!r} does not match its header: expected shape "
                f"{want[0]} {want[1]} with sha256 {str(meta.get('sha256'))[:12]}…, got "
                f"{list(arr.shape)} {arr.dtype} with sha256 {_sha256(arr)[:12]}…"
            )
        # an actor without a box has infinite bounds; everything else must be finite
        bad = np.isnan(arr) if name in _UNBOUNDED_OK else ~np.isfinite(arr)
        if np.any(bad):
            raise BundleError(f"guard bundle {path}: array {name!r} holds NaN/inf")
        out[name] = arr
    return out


def load(path: str | os.PathLike[str], task: Task | str | None = None,
         max_batch: int = 256, on_invalid: str | None = None) -> BundledGuardrail:
    """Rebuild the guard stored in the bundle at ``path``, ready to :meth:`decide`.

    With ``task`` (an adapter or a registered name) the bundle's feature spec is checked
    against it first. ``on_invalid`` (``raise``, ``stop`` or ``recovery``) overrides the
    bundle's :attr:`GuardConfig.on_invalid`, the deployment's policy for bad input.

    Raises :class:`~guardrl.errors.ArtifactError` (no file),
    :class:`~guardrl.errors.NotABundleError` (another kind of file),
    :class:`~guardrl.errors.BundleTruncatedError` (cut short or damaged),
    :class:`~guardrl.errors.BundleVersionError` (another format version) and
    :class:`~guardrl.errors.SpecMismatchError` (features differ from ``task``'s).
    """
    bundle = read_bundle(path)
    if task is not None:
        if isinstance(task, str):
            from guardrl.tasks import make_task

            task = make_task(task)
        bundle.spec.check_task(task)
    if on_invalid is not None:
        try:
            config = dataclasses.replace(bundle.config, on_invalid=on_invalid)
        except ConfigError as exc:
            raise ConfigError(f"load: {exc}") from exc
        bundle = dataclasses.replace(bundle, config=config)
    return bundle.guard(max_batch=max_batch)


# --------------------------------------------------------------------------------------
# From a trained run folder (the `guardrl export` command)
# --------------------------------------------------------------------------------------


