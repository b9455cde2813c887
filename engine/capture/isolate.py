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
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from periscope.engine.errors import InputError, LimitError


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


def _limit_memory(extra: int) -> None:
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = _address_space_now() + extra
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))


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
    """
    _die_with_parent()
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    try:
        _limit_memory(limits.memory_bytes)
    except (OSError, ValueError):
        pass
    for i, item in enumerate(items):
        conn.send(("start", i, None))
        try:
            result = func(item, limits)
        except LimitError as exc:
            conn.send(("limit", i, one_line(exc)))
            return
        except InputError as exc:
            conn.send(("named", i, one_line(exc)))
            return
        except MemoryError:
            conn.send(("error", i, f"ran out of memory (limit {limits.memory_bytes >> 20} MiB)"))
            return
        except Exception as exc:  # noqa: BLE001 - anything a decoder raises is the file's fault
            conn.send(("error", i, one_line(f"cannot decode ({type(exc).__name__}: {exc})")))
            return
        conn.send(("done", i, result))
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
) -> list[Any]:
    """``[func(item, limits) for item in items]``, computed in a spawned, limited child.

    Parameters
    ----------
    func : callable
        A module-level function (it is imported by name in the child);
        its results must be picklable and should be small.
    items : sequence
        Picklable arguments, one per file.
    names : sequence of str
        The file name of each item, for messages.
    limits : DecodeLimits, optional

    Raises
    ------
    InputError
        ``"<name>: <problem>"`` for the first item that fails, times out or
        kills the child; :class:`LimitError` (a subclass) for a file over
        the size limit.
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
            if remaining <= 0 or not receiver.poll(remaining):
                what = (
                    f"decoding timed out after {limits.timeout_s:g} s"
                    if started
                    else f"the decoder process did not start within {limits.startup_s:g} s"
                )
                raise InputError(f"{names[current]}: {what}")
            try:
                kind, index, payload = receiver.recv()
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
            current = index
            if kind == "start":
                started = True
                deadline = time.monotonic() + limits.timeout_s
            elif kind == "done":
                results.append(payload)
            elif kind == "named":
                raise InputError(payload)
            elif kind == "limit":
                raise LimitError(payload)
            else:
                raise InputError(f"{names[index]}: {payload}")
    finally:
        receiver.close()
        if launched:
            if proc.is_alive():
                proc.kill()
            proc.join(10)
    return results
