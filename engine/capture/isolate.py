"""Running untrusted decoders in a child process that may crash, hang or blow up.

Camera raw decoders (LibRaw) have a long history of memory-safety bugs
triggered by crafted files, and image and MATLAB readers can be made to
allocate without bound. :func:`run_isolated` therefore decodes in a fresh
process started with ``spawn`` (no state shared with the caller, no forked
OpenCL or thread pools), limits its address space (``RLIMIT_AS``: what it
has after start-up plus :attr:`DecodeLimits.memory_bytes`) and gives each
file a wall-clock budget. Whatever goes wrong in the child — an exception, a
segmentation fault, an allocation refused by the limit, a hang — reaches the
caller as one :class:`InputError` line naming the file (a
:class:`LimitError` where the header claims more pixels than
:attr:`DecodeLimits.max_megapixels`); the child is killed and reaped, never
left behind.

The child is confined or it decodes nothing: when its address-space limit
cannot be set it stops with an :class:`~periscope.engine.errors.IsolationError`
(fail closed). It keeps the caller's user: the decoders open the files by
path, and a job's folder need not be readable by anyone else.

Nothing the child sends is unpickled: each message is a small JSON header
followed by the raw bytes of the arrays it names (numeric dtypes only, each
no longer than the memory limit), decoded by :func:`decode_message` into
plain values, tuples, dicts, arrays and the dataclasses registered with
:func:`register_result_type`.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import multiprocessing
import os
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from periscope.engine.errors import InputError, IsolationError, LimitError, StoppedError

#: Largest JSON header of one message from the child, bytes.
MAX_HEADER_BYTES = 16 << 20
#: How often the caller looks at ``stop`` while the child works, seconds.
STOP_POLL = 0.1
#: Array kinds a message may carry: bool, signed, unsigned, float.
_ARRAY_KINDS = "biuf"
#: The dataclasses a result may hold: "module:qualname" → class.
_RESULT_TYPES: dict[str, type] = {}


def register_result_type(cls: type) -> type:
    """Allow instances of the dataclass ``cls`` in results (usable as a decorator)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    _RESULT_TYPES[f"{cls.__module__}:{cls.__qualname__}"] = cls
    return cls


def _encode(value: Any, arrays: list[np.ndarray]) -> Any:
    """``value`` as JSON; arrays appended to ``arrays``. Every JSON object is a tag."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, np.generic):
        return _encode(value.item(), arrays)
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in _ARRAY_KINDS:
            raise TypeError(f"cannot send an array of dtype {value.dtype}")
        a = np.ascontiguousarray(value)
        arrays.append(a)
        return {"array": len(arrays) - 1, "dtype": a.dtype.str, "shape": list(a.shape)}
    if isinstance(value, tuple):
        return {"tuple": [_encode(v, arrays) for v in value]}
    if isinstance(value, list):
        return [_encode(v, arrays) for v in value]
    if isinstance(value, dict):
        return {"dict": [[str(k), _encode(v, arrays)] for k, v in value.items()]}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        key = f"{type(value).__module__}:{type(value).__qualname__}"
        if key not in _RESULT_TYPES:
            raise TypeError(f"{key} is not a registered result type")
        fields = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
        return {"dataclass": key, "fields": _encode(fields, arrays)}
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"cannot send a {type(value).__name__}")


def _decode(value: Any, arrays: Sequence[np.ndarray]) -> Any:
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, list):
        return [_decode(v, arrays) for v in value]
    if not isinstance(value, dict) or len(value) not in (1, 2, 3):
        raise ValueError("malformed message")
    if "array" in value:
        return arrays[int(value["array"])]
    if "tuple" in value:
        return tuple(_decode(v, arrays) for v in value["tuple"])
    if "dict" in value:
        return {str(k): _decode(v, arrays) for k, v in value["dict"]}
    if "dataclass" in value:
        cls = _RESULT_TYPES.get(str(value["dataclass"]))
        if cls is None:
            module = str(value["dataclass"]).partition(":")[0]
            if module.startswith("periscope."):
                importlib.import_module(module)  # registers its types
            cls = _RESULT_TYPES.get(str(value["dataclass"]))
        if cls is None:
            raise ValueError(f"unknown result type {str(value['dataclass'])[:80]}")
        return cls(**_decode(value["fields"], arrays))
    raise ValueError("malformed message")


def send_message(conn: Any, kind: str, index: int, payload: Any = None) -> None:
    """Send one message: a JSON header, then the raw bytes of each array in ``payload``."""
    arrays: list[np.ndarray] = []
    body = _encode(payload, arrays)
    specs = [{"dtype": a.dtype.str, "shape": list(a.shape)} for a in arrays]
    header = {"kind": kind, "index": index, "payload": body, "arrays": specs}
    conn.send_bytes(json.dumps(header).encode())
    for a in arrays:
        conn.send_bytes(a.reshape(-1).view(np.uint8).data)


def _array_from(spec: Any, buffer: bytes) -> np.ndarray:
    dtype = np.dtype(str(spec["dtype"]))
    if dtype.kind not in _ARRAY_KINDS or dtype.hasobject or dtype.fields is not None:
        raise ValueError(f"array dtype {dtype} refused")
    shape = tuple(int(n) for n in spec["shape"])
    if any(n < 0 for n in shape) or int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != len(
        buffer
    ):
        raise ValueError("array size does not match its bytes")
    return np.frombuffer(buffer, dtype=dtype).reshape(shape).copy()


def decode_message(conn: Any, *, max_array_bytes: int) -> tuple[str, int, Any]:
    """Receive one message of :func:`send_message`: ``(kind, index, payload)``.

    Raises
    ------
    ValueError
        A header or array that is malformed, too long or of a refused dtype.
    EOFError, OSError
        The other end is gone.
    """
    header = json.loads(conn.recv_bytes(MAX_HEADER_BYTES))
    if not isinstance(header, dict) or not isinstance(header.get("arrays"), list):
        raise ValueError("malformed message")
    arrays = [_array_from(spec, conn.recv_bytes(max_array_bytes)) for spec in header["arrays"]]
    kind, index = str(header["kind"]), int(header["index"])
    return kind, index, _decode(header.get("payload"), arrays)


@dataclass(frozen=True)
class DecodeLimits:
    """Resource limits of the decoder process.

    Attributes
    ----------
    timeout_s : float
        Wall-clock seconds allowed per file.
    memory_bytes : int
        Address space the child may add to what it holds after start-up.
    max_megapixels : float
        Largest sensor or image accepted, in millions of pixels; checked
        from the header before any pixel data is decoded.
    startup_s : float
        Seconds allowed for the child to start (import Python and NumPy).
    """

    timeout_s: float = 120.0
    memory_bytes: int = 4 << 30
    max_megapixels: float = 200.0
    startup_s: float = 120.0


def one_line(text: object) -> str:
    """``text`` with every run of whitespace (newlines included) made one space."""
    return " ".join(str(text).split())


def _address_space_now() -> int:
    try:
        with open("/proc/self/statm") as fh:
            pages = int(fh.read().split()[0])
        return pages * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _limit_memory(extra: int) -> str | None:
    """Cap this process's address space at what it holds now plus ``extra`` bytes.

    Returns why it could not be done (then nothing may be decoded), else None.
    """
    try:
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        now = _address_space_now()
        if now <= 0 or extra <= 0:
            # an unknown start, or a limit the kernel would read as (nearly) none
            return f"cannot limit the decoder's memory (no valid limit from {extra} bytes)"
        limit = now + extra
        if hard != resource.RLIM_INFINITY:
            limit = min(limit, hard)
        resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        soft = resource.getrlimit(resource.RLIMIT_AS)[0]
        if soft != limit or soft == resource.RLIM_INFINITY:
            return "cannot limit the decoder's memory (the limit did not take effect)"
    except (ImportError, OSError, ValueError) as exc:
        return f"cannot limit the decoder's memory ({type(exc).__name__}: {exc})"
    return None


def _die_with_parent() -> None:
    """Have the kernel kill this process when its parent dies (Linux).

    A caller killed mid-decode (a service worker cancelled or timed out)
    then leaves no decoder behind.
    """
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _child(
    conn: Any, func: Callable[[Any, DecodeLimits], Any], items: Sequence[Any], limits: DecodeLimits
) -> None:
    """The child's main: decode each item in turn, reporting before and after.

    Native decoders print their complaints on the C streams; they are sent to
    /dev/null so that the caller's terminal shows only the one-line error.
    Without its memory limit the child decodes nothing (``fatal``).
    """
    _die_with_parent()
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    problem = _limit_memory(limits.memory_bytes)
    if problem is not None:
        send_message(conn, "fatal", 0, problem)
        return
    for i, item in enumerate(items):
        send_message(conn, "start", i)
        try:
            result = func(item, limits)
        except LimitError as exc:
            send_message(conn, "limit", i, [one_line(exc), exc.limit])
            return
        except InputError as exc:
            send_message(conn, "named", i, one_line(exc))
            return
        except MemoryError:
            why = f"ran out of memory (limit {limits.memory_bytes >> 20} MiB)"
            send_message(conn, "error", i, why)
            return
        except Exception as exc:  # noqa: BLE001 - anything a decoder raises is the file's fault
            send_message(conn, "error", i, f"cannot decode ({type(exc).__name__})")
            return
        send_message(conn, "done", i, result)
    conn.close()


def _signal_name(code: int) -> str:
    try:
        return signal.Signals(-code).name
    except ValueError:
        return f"signal {-code}"


def run_isolated(
    func: Callable[[Any, DecodeLimits], Any],
    items: Sequence[Any],
    names: Sequence[str],
    *,
    limits: DecodeLimits | None = None,
    stop: Callable[[], str | None] | None = None,
) -> list[Any]:
    """``[func(item, limits) for item in items]``, computed in a spawned, limited child.

    Parameters
    ----------
    func : callable
        A module-level function (it is imported by name in the child); its
        results may hold plain values, tuples, lists, dicts, numeric arrays
        and registered dataclasses (:func:`register_result_type`), and
        should be small.
    items : sequence
        Picklable arguments, one per file.
    names : sequence of str
        The file name of each item, for messages.
    limits : DecodeLimits, optional
    stop : callable, optional
        Asked every :data:`STOP_POLL` seconds while the child works; a
        string (why) kills the child and raises :class:`StoppedError`.

    Raises
    ------
    InputError
        ``"<name>: <problem>"`` for the first item that fails, times out or
        kills the child; :class:`LimitError` (a subclass) for a file over
        the size limit.
    IsolationError
        The child could not limit its memory (nothing was decoded).
    StoppedError
        ``stop`` said so.
    """
    limits = limits or DecodeLimits()
    ctx = multiprocessing.get_context("spawn")
    receiver, sender = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(sender, func, list(items), limits), daemon=True)
    results: list[Any] = []
    current = 0
    started = False
    launched = False
    try:
        proc.start()
        launched = True
        sender.close()
        deadline = time.monotonic() + limits.startup_s
        while len(results) < len(items):
            remaining = deadline - time.monotonic()
            if remaining > 0 and not receiver.poll(min(remaining, STOP_POLL)):
                why = stop() if stop is not None else None
                if why:
                    raise StoppedError(why)
                continue
            if remaining <= 0:
                what = (
                    f"decoding timed out after {limits.timeout_s:g} s"
                    if started
                    else f"the decoder process did not start within {limits.startup_s:g} s"
                )
                raise InputError(f"{names[current]}: {what}")
            try:
                kind, index, payload = decode_message(
                    receiver, max_array_bytes=max(limits.memory_bytes, 1 << 20)
                )
            except (EOFError, OSError):
                proc.join(5)
                code = proc.exitcode
                why = (
                    f"killed by {_signal_name(code)}"
                    if code is not None and code < 0
                    else f"exit status {code}"
                )
                raise InputError(
                    f"{names[current]}: the decoder crashed on this file ({why})"
                ) from None
            except (ValueError, TypeError, KeyError, IndexError) as exc:
                raise InputError(
                    f"{names[current]}: the decoder sent a malformed answer ({type(exc).__name__})"
                ) from None
            if not 0 <= index < len(items):
                raise InputError(f"{names[current]}: the decoder sent a malformed answer")
            current = index
            if kind == "start":
                started = True
                deadline = time.monotonic() + limits.timeout_s
            elif kind == "done":
                results.append(payload)
            elif kind == "named":
                raise InputError(str(payload))
            elif kind == "limit":
                message, what = payload
                raise LimitError(str(message), limit=str(what))
            elif kind == "fatal":
                raise IsolationError(f"the decoder process refused to run: {payload}")
            else:
                raise InputError(f"{names[index]}: {payload}")
    finally:
        receiver.close()
        if launched:
            if proc.is_alive():
                proc.kill()
            proc.join(10)
    return results
