"""Reading what users hand to lpwm without trusting it, and writing without losing anything.

Every command reads files that someone else may have written (datasets, run folders, policy
folders, weight files) and writes into folders that may be full, read-only or shared. The checks
they all need live here, so that each is written (and tested) once:

- `path_inside`: a relative path from an index resolved inside its folder (never `..`, never
  absolute), so that an index cannot point a reader at another folder;
- `restricted_unpickle`: a pickle read with an unpickler that builds numpy arrays, numpy
  scalars and plain containers only; any other global (a function that runs code) is refused
  before it is called;
- `load_torch_state_dict` / `load_safetensors`: weight files read without executing code, and
  every way they can be wrong turned into one line that names the file (never an advice to load
  unsafely);
- `read_json_file`, `read_jsonl`, `get_field`: JSON records whose missing keys and wrong types are
  reported as "FILE: field KEY: expected ..., got ..." instead of KeyError or TypeError;
- `FolderLock`: an exclusive lock on a folder (flock on a lock file inside it), held by the one
  process that writes there and released by the kernel when that process ends, however it ends;
- `check_writable`, `cleanup_on_error`, `os_error_message`: output checked before the work that
  fills it, temporary files removed when a write fails, OSErrors said in one line;
- `check_budget`: a size estimate refused past a stated limit unless the caller forces it.
"""
from __future__ import annotations

import io
import json
import math
import os
import pickle
import re
import socket
import tempfile
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import numpy as np


class UnsafeInputError(ValueError):
    """A file or an entry of a file that lpwm refuses to use (the message says why)."""


# ---------------------------------------------------------------------------------------------
# paths named inside an index


def path_inside(root: str | os.PathLike, rel: Any, where: str,
                error: type[Exception] = UnsafeInputError) -> Path:
    """`root / rel` for a relative path `rel` read from a file (`where` names the file and the
    entry); `error` when `rel` is not a non-empty string, is absolute, or climbs out of `root`
    with `..`. The check is on the text of the path: symbolic links that the folder's owner put
    inside the folder are followed as the operating system follows them."""
    if not isinstance(rel, str) or not rel.strip():
        raise error(f"{where}: expected a relative path (a non-empty string), got {rel!r}")
    if "\x00" in rel:
        raise error(f"{where}: the path {rel!r} contains a NUL character")
    for flavour in (PurePosixPath(rel), PureWindowsPath(rel)):
        if flavour.is_absolute() or flavour.drive or flavour.root:
            raise error(f"{where}: {rel!r} is an absolute path; paths in this file must be "
                        f"relative to {root}")
    parts = PurePosixPath(rel.replace("\\", "/")).parts
    depth = 0
    for part in parts:
        depth += -1 if part == ".." else (0 if part == "." else 1)
        if depth < 0:
            raise error(f"{where}: {rel!r} points outside {root}; paths in this file must stay "
                        "inside its folder")
    if depth == 0:
        raise error(f"{where}: {rel!r} names the folder itself, not a file or folder inside it")
    return Path(root) / rel


# ---------------------------------------------------------------------------------------------
# pickles of numpy arrays

_RECONSTRUCT = np.zeros(1).__reduce__()[0]  # numpy's array reconstruct function, any version
_SCALAR = np.float32(0).__reduce__()[0]


def _safe_globals() -> dict[tuple[str, str], Any]:
    import _codecs
    import collections

    allowed: dict[tuple[str, str], Any] = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("_codecs", "encode"): _codecs.encode,  # how protocol-2 pickles store bytes
    }
    for module in ("builtins", "__builtin__"):  # __builtin__: pickles written by Python 2
        for cls in (set, frozenset, bytearray, complex):
            allowed[(module, cls.__name__)] = cls
    for module in ("numpy.core", "numpy._core"):  # numpy 1 and numpy 2 spell them so
        allowed[(f"{module}.multiarray", "_reconstruct")] = _RECONSTRUCT
        allowed[(f"{module}.multiarray", "scalar")] = _SCALAR
        allowed[(f"{module}.numeric", "_frombuffer")] = _frombuffer
    return allowed


def _frombuffer(buf, dtype, shape, order):
    """What numpy's protocol-5 pickles call to rebuild an array (never an object array)."""
    if np.dtype(dtype).hasobject:
        raise pickle.UnpicklingError("numpy._core.numeric._frombuffer")
    return np.frombuffer(buf, dtype=dtype).reshape(shape, order=order)


class _ArraysOnlyUnpickler(pickle.Unpickler):
    """Builds numpy arrays, numpy scalars, dtypes and plain containers (dict, list, tuple, set,
    str, bytes, numbers); any other global raises `pickle.UnpicklingError` before it is called."""

    _allowed = _safe_globals()

    def find_class(self, module: str, name: str):
        try:
            return self._allowed[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(f"{module}.{name}") from None


def restricted_unpickle(data: bytes, where: str, hint: str = "",
                        error: type[Exception] = UnsafeInputError) -> Any:
    """The object in pickle `data` (read from `where`), if it consists of numpy arrays and plain
    containers only. Anything else, or a corrupt pickle, raises `error` naming `where`; `hint`
    (how to convert the file) is appended to the message of a refused global."""
    try:
        return _ArraysOnlyUnpickler(io.BytesIO(data), encoding="latin1").load()
    except pickle.UnpicklingError as e:
        name = str(e)
        if re.fullmatch(r"[\w.]+\.[\w]+", name):
            raise error(f"{where}: refused: the pickle calls {name}, and lpwm reads only numpy "
                        f"arrays and plain lists, dicts and numbers from pickles (a pickle can "
                        f"run any code when it is loaded){'; ' + hint if hint else ''}") from None
        raise error(f"{where}: not a readable pickle ({name})") from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            MemoryError, OverflowError) as e:
        raise error(f"{where}: not a readable pickle of arrays ({type(e).__name__}: "
                    f"{_first_line(e)})") from None


def _first_line(e: BaseException, limit: int = 200) -> str:
    text = str(e).strip()
    return (text.splitlines()[0] if text else type(e).__name__)[:limit]


# ---------------------------------------------------------------------------------------------
# weight files

_TORCH_GLOBAL = re.compile(r"(?:GLOBAL|global:?) ([\w.]+)")


def load_torch_state_dict(path: str | os.PathLike, what: str = "weights",
                          error: type[Exception] = UnsafeInputError) -> dict:
    """A dict (of tensors, possibly nested) from a `torch.save` file, read with
    `torch.load(weights_only=True)`. A file that needs anything else, is truncated or is no torch
    file raises `error` saying so in one line; torch's own advice to load it unsafely is never
    repeated."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: no such file ({what})")
    try:
        with warnings.catch_warnings():  # torch's warnings about odd pickles: the error says it
            warnings.simplefilter("ignore")
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        found = _TORCH_GLOBAL.search(str(e))
        why = (f"it refers to {found.group(1)}, which a plain state dict never does"
               if found else "it holds objects other than tensors and plain containers")
        raise error(f"{path}: not a plain state dict of tensors ({what}): {why}; lpwm reads "
                    "weight files without executing code, so it cannot use this one") from None
    except (RuntimeError, EOFError, ValueError, OSError, KeyError, IndexError) as e:
        raise error(f"{path}: not a readable torch weights file ({what}): truncated, corrupt or "
                    f"of another format ({type(e).__name__}: {_torch_reason(e)})") from None
    if not isinstance(obj, dict):
        raise error(f"{path}: expected a state dict (a mapping of names to tensors) ({what}), "
                    f"got {type(obj).__name__}")
    return obj


def _torch_reason(e: BaseException) -> str:
    text = str(e)
    if "central directory" in text or "zip archive" in text:
        return "not a complete zip archive: the file may be cut short"
    line = _first_line(e)
    return "unreadable" if "weights_only" in text else line


def load_safetensors(path: str | os.PathLike, device: str = "cpu",
                     error: type[Exception] = UnsafeInputError) -> dict:
    """{name: tensor} of a .safetensors file; `error` naming the file when it is not one."""
    from safetensors.torch import load_file

    try:
        return load_file(str(path), device=device)
    except FileNotFoundError:
        raise error(f"{path}: file is missing") from None
    except Exception as e:  # SafetensorError, OSError, RuntimeError: all mean "not readable"
        raise error(f"{path}: not a readable safetensors file ({_first_line(e)})") from None


def safetensors_from_bytes(data: bytes, where: str,
                           error: type[Exception] = UnsafeInputError) -> dict:
    """`load_safetensors` for bytes already read (`where` names their file)."""
    from safetensors.torch import load

    try:
        return load(data)
    except Exception as e:
        raise error(f"{where}: not a readable safetensors file ({_first_line(e)})") from None


# ---------------------------------------------------------------------------------------------
# JSON records

_TYPE_NAMES = {int: "an integer", float: "a number", str: "a string", bool: "true or false",
               dict: "an object", list: "a list", type(None): "null"}


def read_json_file(path: str | os.PathLike, error: type[Exception] = UnsafeInputError,
                   expect: type | None = dict) -> Any:
    """The JSON value in `path` (UTF-8); `error` naming the file when it cannot be read, is not
    UTF-8 or not JSON, or (expect) is not of the expected type."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise error(f"{path}: file is missing") from None
    except OSError as e:
        raise error(f"{path}: cannot read ({os_error_message(e)})") from None
    except UnicodeDecodeError as e:
        raise error(f"{path}: not UTF-8 text (byte {e.start}: {e.reason})") from None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise error(f"{path}: not valid JSON ({e})") from None
    if expect is not None and not isinstance(value, expect):
        raise error(f"{path}: expected a JSON {_json_name(expect)}, got {_json_kind(value)}")
    return value


def _json_name(tp: type) -> str:
    return {dict: "object", list: "list"}.get(tp, tp.__name__)


def _json_kind(value: Any) -> str:
    for tp, name in ((bool, "true/false"), (dict, "an object"), (list, "a list"),
                     (str, "a string"), (int, "a number"), (float, "a number")):
        if isinstance(value, tp):
            return name
    return "null" if value is None else type(value).__name__


def get_field(record: Any, key: str | tuple[str, ...], expect: type | tuple[type, ...], where: str,
              error: type[Exception] = UnsafeInputError, default: Any = ...) -> Any:
    """record[key] checked to be of type `expect`; `key` may be dotted ("health.good") or a
    tuple of keys (for keys holding dots). Missing keys take `default` when one is given.
    Integers are not booleans here, and an int is accepted where a float is expected. `error`
    says "WHERE: field KEY: expected ..., got ..."."""
    parts = tuple(key) if isinstance(key, tuple) else tuple(key.split("."))
    key = ".".join(parts)
    node = record
    for i, part in enumerate(parts):
        if not isinstance(node, dict):
            field = f"field {'.'.join(parts[:i])!r}: " if i else ""
            raise error(f"{where}: {field}expected an object, got {_json_kind(node)}")
        if part not in node:
            if default is not ...:
                return default
            raise error(f"{where}: field {key!r} is missing")
        node = node[part]
    types = expect if isinstance(expect, tuple) else (expect,)
    if float in types:
        types = types + (int,)
    ok = isinstance(node, types) and not (isinstance(node, bool) and bool not in types)
    if float in types and ok and isinstance(node, float) and not math.isfinite(node):
        ok = False
    if not ok:
        names = " or ".join(_TYPE_NAMES.get(t, t.__name__) for t in (
            expect if isinstance(expect, tuple) else (expect,)))
        raise error(f"{where}: field {key!r}: expected {names}, got {node!r:.80}")
    return node


def read_jsonl(path: str | os.PathLike) -> tuple[list[dict], list[str]]:
    """(records, problems) of a JSON-lines file: each line that is not UTF-8, not JSON or not an
    object is left out and described in `problems` ("FILE line N: ..."); a file that is being
    appended to may end in a half line, which is a problem like any other."""
    path = Path(path)
    records, problems = [], []
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return records, problems
    except OSError as e:
        return records, [f"{path}: cannot read ({os_error_message(e)})"]
    for n, raw in enumerate(data.split(b"\n"), 1):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw.decode("utf-8"))
        except UnicodeDecodeError:
            problems.append(f"{path} line {n}: not UTF-8 text")
            continue
        except json.JSONDecodeError as e:
            problems.append(f"{path} line {n}: not valid JSON ({e.msg})")
            continue
        if not isinstance(rec, dict):
            problems.append(f"{path} line {n}: expected a JSON object, got {_json_kind(rec)}")
            continue
        records.append(rec)
    return records, problems


# ---------------------------------------------------------------------------------------------
# writing


def os_error_message(e: OSError) -> str:
    """'PATH: No space left on device' (or the error's own text when it names no file)."""
    reason = e.strerror or str(e) or type(e).__name__
    if e.filename is not None:
        return f"{e.filename}: {reason}"
    return reason


def check_writable(path: str | os.PathLike, what: str) -> Path:
    """Before the work that produces `path` (a file to be written): its folder exists or can be
    created, and a file can be created in it; `OutputError` naming `what` and the path if not."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{what} {path}: is a folder; give a file name")
    folder = path.parent if str(path.parent) else Path(".")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OutputError(f"{what} {path}: cannot write there ({os_error_message(e)})") from None
    return path


class OutputError(OSError):
    """An output cannot be written (read-only folder, disk full); the message says which."""

    def __str__(self) -> str:  # one line, without "[Errno ...]"
        return str(self.args[0]) if self.args else "cannot write the output"


@contextmanager
def cleanup_on_error(*paths: str | os.PathLike) -> Iterator[None]:
    """Remove `paths` (temporary files) when the body raises, then re-raise."""
    try:
        yield
    except BaseException:
        for p in paths:
            try:
                Path(p).unlink(missing_ok=True)
            except OSError:
                pass
        raise


def check_budget(what: str, nbytes: float, limit: float, force: bool, flag: str = "--force") -> None:
    """Refuse work whose estimated size `nbytes` exceeds `limit` bytes unless `force`."""
    if nbytes > limit and not force:
        raise UnsafeInputError(f"{what} needs about {format_bytes(nbytes)}, more than the "
                               f"{format_bytes(limit)} lpwm allows without asking; pass {flag} "
                               "to go ahead")


def format_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} PiB"


# ---------------------------------------------------------------------------------------------
# one writer per folder

LOCK_FILE = ".lock"


class FolderLock:
    """An exclusive lock on `folder`, taken with flock on `folder/.lock` (created when missing;
    its text names the holder). `acquire` raises `FolderBusyError` when another process (or
    another lock object in this process) holds it. The kernel releases the lock when the holder
    exits in any way, SIGKILL included; `release` does it earlier."""

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_FILE
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self, what: str = "folder") -> FolderLock:
        import fcntl

        if self._fd is not None:
            return self
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = _read_holder(fd)
            os.close(fd)
            raise FolderBusyError(f"{self.folder}: another lpwm process{holder} is writing this "
                                  f"{what}; wait for it to finish (or stop it) and try again") from None
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"pid {os.getpid()} on {socket.gethostname()} since "
                         f"{time.strftime('%Y-%m-%dT%H:%M:%S')}\n".encode())
        except OSError:
            pass  # a full disk must not stop the lock from working
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()


class FolderBusyError(UnsafeInputError):
    """Another process holds the lock of a folder."""


def _read_holder(fd: int) -> str:
    try:
        text = os.pread(fd, 200, 0).decode("utf-8", "replace").strip()
    except OSError:
        return ""
    return f" ({text})" if text else ""
