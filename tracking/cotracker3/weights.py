"""Official CoTracker3 checkpoints: download, record size + sha256, verify and load strictly.

The checksums are recorded in ``cotracker3_weights.json`` beside the files on the first download
that loads strictly as its kind (trust on first use); later checks compare against that record.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import urllib.request
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from tracking.checkpoints import FILENAMES, Kind, checkpoint_path, default_dir
from tracking.cotracker3.model import INPUT_DIM, CoTracker3Base
from tracking.cotracker3.offline import CoTracker3Offline
from tracking.cotracker3.online import CoTracker3Online

log = logging.getLogger(__name__)

BASE_URL = "https://huggingface.co/facebook/cotracker3/resolve/main"
URLS: dict[Kind, str] = {k: f"{BASE_URL}/{name}" for k, name in FILENAMES.items()}
MANIFEST = "cotracker3_weights.json"
WINDOW_LEN: dict[Kind, int] = {"online": 16, "offline": 60}
DDP_PREFIX = "module."
HOW_TO_GET = "run `stereotap weights download [--dir D]` or fetch it from {url}"


class WeightsError(OSError):
    """A checkpoint is unusable: wrong size or checksum, unreadable, or not loadable strictly."""


class WeightsMissingError(WeightsError, FileNotFoundError):
    """A checkpoint file is not where it was looked for."""


@dataclass(frozen=True)
class WeightsCheck:
    """Outcome of checking one checkpoint file."""

    path: Path
    kind: Kind
    size: int
    sha256: str
    recorded: bool  # True when size and sha256 were compared with the manifest


def kind_of(path: Path) -> Kind | None:
    """Guess the checkpoint kind from its file name (None if it says neither)."""
    name = path.name.lower()
    for kind in ("offline", "online"):
        if kind in name:
            return kind
    return None


def sha256_of(path: Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _read_manifest(directory: Path) -> dict[str, dict[str, object]]:
    path = directory / MANIFEST
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise WeightsError(f"{path}: unreadable checksum record ({err})") from err


def _write_manifest(directory: Path, manifest: dict[str, dict[str, object]]) -> None:
    tmp = directory / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    tmp.replace(directory / MANIFEST)


def _missing(path: Path, kind: Kind | None) -> WeightsMissingError:
    url = URLS[kind] if kind else BASE_URL
    what = "is a folder, not a weights file" if path.is_dir() else "not found"
    return WeightsMissingError(f"CoTracker3 weights {what}: {path}; " + HOW_TO_GET.format(url=url))


def build_model(kind: Kind) -> CoTracker3Base:
    """A fresh, randomly initialised model of the given kind (eval mode)."""
    model = CoTracker3Online() if kind == "online" else CoTracker3Offline()
    return model.eval()


def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """Load a checkpoint's state_dict as float32 tensors.

    Unwraps a top-level ``model`` key (as the reference loader does) and strips a ``module.``
    prefix that every key carries (a model saved from inside DataParallel/DDP).
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise _missing(path, kind_of(path))
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many kinds on corrupt files
        log.debug("%s: torch.load failed: %s", path, err)  # torch's text can run to a page
        raise WeightsError(
            f"{path}: cannot be read as a torch checkpoint ({type(err).__name__}: "
            f"{_load_error_line(err)}; a partial download, a page saved in its place, or not "
            "a plain state_dict?)"
        ) from err
    if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
        state = state["model"]
    if not isinstance(state, dict):
        raise WeightsError(f"{path}: expected a state_dict, found {type(state).__name__}")
    others = [str(k) for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if others:
        raise WeightsError(f"{path}: not a state_dict, {_listing('non-tensor entries', others)}")
    if state and all(k.startswith(DDP_PREFIX) for k in state):
        state = {k[len(DDP_PREFIX) :]: v for k, v in state.items()}
    return {k: v.float() if v.is_floating_point() else v for k, v in state.items()}


def _load_error_line(err: BaseException, max_chars: int = 160) -> str:
    """The informative part of a torch.load error: its first sentence, or, for a refused
    weights-only unpickling, the unpickler's own reason (torch's text around it is advice)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(err))
    marker = "WeightsUnpickler error:"
    if marker in text:
        text = text.split(marker, 1)[1]
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    first = lines[0] if lines else "no message"
    sentence = first.split(". ", 1)[0].rstrip(".")
    return sentence if len(sentence) <= max_chars else sentence[: max_chars - 3] + "..."


def _listing(what: str, names: list[str], first: int = 5) -> str:
    """'12 missing (a, b, c, d, e, ...)': a count and the first few names."""
    more = ", ..." if len(names) > first else ""
    return f"{len(names)} {what} ({', '.join(names[:first])}{more})"


def _state_kind(state: dict[str, torch.Tensor]) -> Kind | None:
    """The kind whose time_emb shape (1, window_len, 1110) the state holds, if either."""
    emb = state.get("time_emb")
    for kind, length in WINDOW_LEN.items():
        if emb is not None and tuple(emb.shape) == (1, length, INPUT_DIM):
            return kind
    return None


def _kind_from_state(path: Path, state: dict[str, torch.Tensor]) -> Kind:
    kind = _state_kind(state)
    if kind is not None:
        return kind
    emb = state.get("time_emb")
    shape = tuple(emb.shape) if emb is not None else None
    raise WeightsError(
        f"{path}: not a CoTracker3 online/offline checkpoint (time_emb {shape}, expected "
        f"(1, 16, {INPUT_DIM}) online or (1, 60, {INPUT_DIM}) offline)"
    )


def _load_strict(model: CoTracker3Base, state: dict[str, torch.Tensor], path: Path) -> None:
    """load_state_dict(strict=True), refusing first with a short list of what does not fit."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [
        f"{k} {tuple(v.shape)} vs {tuple(own[k].shape)}"
        for k, v in state.items()
        if k in own and v.shape != own[k].shape
    ]
    problems = [
        _listing(what, names)
        for what, names in (
            ("missing", missing),
            ("unexpected", unexpected),
            ("of another shape", shapes),
        )
        if names
    ]
    if problems:
        raise WeightsError(
            f"{path}: does not match the {type(model).__name__} layout: " + "; ".join(problems)
        )
    model.load_state_dict(state, strict=True)


def load_weights(model: CoTracker3Base, path: Path) -> None:
    """Load a checkpoint into ``model`` strictly; errors name the file and what is wrong."""
    state = read_state_dict(path)
    expected: Kind = "online" if isinstance(model, CoTracker3Online) else "offline"
    found = _state_kind(state)
    if found is not None and found != expected:
        raise WeightsError(
            f"{path}: holds the {found} model's weights (time_emb of {WINDOW_LEN[found]} "
            f"frames); the {expected} model needs {FILENAMES[expected]} ({URLS[expected]}); "
            "online and offline checkpoints swapped?"
        )
    _load_strict(model, state, path)


def load_model(
    kind: Kind, path: Path | None = None, device: str | torch.device = "cpu"
) -> CoTracker3Base:
    """Build a ``kind`` model and load its checkpoint (default location unless ``path``)."""
    path = checkpoint_path(kind, path)
    if not path.is_file():
        raise _missing(path, kind)
    model = build_model(kind)
    load_weights(model, path)
    return model.to(device)


def check_weights(path: Path) -> WeightsCheck:
    """Verify one file: size + sha256 against the manifest beside it (if recorded), strict load."""
    path = Path(path).expanduser()
    return _check_as(path, path.name)


def _check_as(path: Path, name: str) -> WeightsCheck:
    """Verify ``path`` as the file called ``name`` in its folder (its record, its kind)."""
    if not path.is_file():
        raise _missing(path, kind_of(path))
    size = path.stat().st_size
    digest = sha256_of(path)
    record = _read_manifest(path.parent).get(name)
    if record is not None and (record.get("size") != size or record.get("sha256") != digest):
        found = f"size/sha256 {size}/{digest[:12]}... differ from the recorded "
        found += f"{record.get('size')}/{str(record.get('sha256'))[:12]}..."
        if name != path.name:  # a download not yet in place
            raise WeightsError(
                f"{path}: download {found} of {name}; it was discarded and {name} left as it was"
            )
        raise WeightsError(
            f"{path}: {found}; the file is damaged or replaced; delete it and "
            + HOW_TO_GET.format(url=URLS.get(kind_of(path) or "online"))
        )
    state = read_state_dict(path)
    kind = _kind_from_state(path, state)
    named = kind_of(Path(name))
    if named is not None and named != kind:
        raise WeightsError(
            f"{path}: named as the {named} checkpoint but holds the {kind} model's weights "
            f"(time_emb of {WINDOW_LEN[kind]} frames); online and offline checkpoints swapped?"
        )
    _load_strict(build_model(kind), state, path)
    return WeightsCheck(path, kind, size, digest, record is not None)


def download_weights(
    directory: Path | None = None,
    kinds: tuple[Kind, ...] = ("online", "offline"),
    force: bool = False,
    urls: dict[Kind, str] | None = None,
) -> list[WeightsCheck]:
    """Fetch the official checkpoints into ``directory``, record and verify them.

    A file already present is kept (and verified) unless ``force``. A download is verified
    before it replaces anything: one that fails is deleted and the file already there, if
    any, is left as it was. A file is recorded in the manifest (size, sha256) only once it
    loads strictly as the expected kind. Later downloads must match the record.
    """
    directory = Path(directory).expanduser() if directory is not None else default_dir()
    directory.mkdir(parents=True, exist_ok=True)
    urls = urls or URLS
    manifest = _read_manifest(directory)
    results = []
    for kind in kinds:
        dest = directory / FILENAMES[kind]
        fetched = force or not dest.is_file()
        path = _fetch(urls[kind], dest) if fetched else dest
        try:
            check = _check_as(path, dest.name)
            if check.kind != kind:
                raise WeightsError(
                    f"{path}: holds the {check.kind} model, not the {kind} one ({urls[kind]})"
                )
        except WeightsError:
            if fetched:
                path.unlink(missing_ok=True)
            raise
        if fetched:
            path.replace(dest)
            check = replace(check, path=dest)
        if not check.recorded:
            manifest[dest.name] = {"size": check.size, "sha256": check.sha256, "url": urls[kind]}
            _write_manifest(directory, manifest)
            log.info("recorded %s (%d bytes)", dest, check.size)
            check = replace(check, recorded=True)
        results.append(check)
    return results


def _fetch(url: str, dest: Path) -> Path:
    """Download to a temporary file beside ``dest`` (returned; the caller moves it into place
    once it has been verified)."""
    tmp = dest.with_suffix(dest.suffix + ".part")
    log.info("downloading %s -> %s", url, dest)
    try:
        with urllib.request.urlopen(url, timeout=60) as resp, tmp.open("wb") as out:
            while block := resp.read(1 << 20):
                out.write(block)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise WeightsError(f"download of {url} failed: {err}") from err
    return tmp
