"""The decoder child (issue 34): ``.npz`` bombs, its messages, its memory limit.

* an ``.npz`` is inflated in the isolated child, never in the caller: the
  command line's peak resident memory stays small on a 216 MB array that
  deflates to 0.2 MB (the old code read it, and a float64 copy, in the
  caller), and a member over the pixel limit is refused from its header;
* the child's answers are JSON plus raw array bytes: a pickle sent down the
  pipe is refused and never run, arrays of object dtype are refused, and a
  :class:`Frame` comes back whole (arrays, tuples, dicts);
* a child whose memory limit cannot be set decodes nothing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from multiprocessing import Pipe
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL_TOML
from periscope.engine.capture.decoders import DecodeRequest, Frame, decode_file
from periscope.engine.capture.isolate import (
    DecodeLimits,
    decode_message,
    run_isolated,
    send_message,
)
from periscope.engine.capture.rectify import Region
from periscope.engine.errors import InputError, IsolationError, LimitError
from test_service_hardening import write_npz_bomb

#: What running ``load_capture`` on a file prints: status lines of the process.
_PROBE = """
import sys
from pathlib import Path
from periscope.engine.capture.ingest import load_capture
from periscope.engine.errors import InputError
from periscope.engine.model.setup import load_setup
setup = load_setup(Path(sys.argv[2]))
try:
    load_capture(Path(sys.argv[1]), setup)
    print("OK")
except InputError as exc:
    print("ERROR", exc)
for line in Path("/proc/self/status").read_text().splitlines():
    if line.startswith(("VmHWM", "VmRSS")):
        print(line)
"""


class Pickled:
    """Unpickling this writes a file: the proof that a message was unpickled."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (Path.write_text, (self.path, "unpickled"))


def test_npz_bomb_is_inflated_only_in_the_child(tmp_path: Path) -> None:
    setup = tmp_path / "small.toml"
    setup.write_text(SMALL_TOML)
    bomb = tmp_path / "zeros.npz"
    write_npz_bomb(bomb, (3000, 3000, 3))  # 216 MB of float64 zeros
    assert bomb.stat().st_size < 1 << 20
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE, str(bomb), str(setup)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    lines = dict(line.split(":", 1) for line in proc.stdout.splitlines()[1:])
    # decoded and resampled in the child; the caller only sees the wall grid
    assert proc.stdout.startswith("ERROR zeros.npz: the image is all zero"), proc.stdout
    hwm_mib = int(lines["VmHWM"].split()[0]) >> 10
    assert hwm_mib < 200, f"the caller's peak RSS was {hwm_mib} MiB"


def test_periscope_run_refuses_any_npz_member_over_the_limit(tmp_path: Path) -> None:
    """The command line: every member is checked, read or not; one line, exit status 2.

    ``junk`` declares 9000 x 9000 x 3 (more elements than any array may
    have) with nothing behind it; the old reader looked only at the members
    it read, and ran the job.
    """
    setup = tmp_path / "small.toml"
    setup.write_text(SMALL_TOML)
    bomb = tmp_path / "big.npz"
    cap = np.ones((16, 20, 3))
    write_npz_bomb(bomb, (9000, 9000, 3), member="junk", extra={"capture": cap}, data=False)
    argv = ["run", str(bomb), "--setup", str(setup), "--out", "o"]
    proc = subprocess.run(
        [sys.executable, "-m", "periscope", *argv],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert proc.returncode == 2, proc.stderr
    assert "big.npz[junk]" in proc.stderr and "too large" in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "o").exists()


def test_npz_headers_are_checked_in_the_child_too(tmp_path: Path) -> None:
    bomb = tmp_path / "b.npz"
    write_npz_bomb(bomb, (2000, 2000, 3))
    request = DecodeRequest(path=str(bomb), region=Region(), grid=(16, 20))
    limits = DecodeLimits(max_megapixels=1.0)
    with pytest.raises(LimitError, match=r"b.npz\[capture\]: array of shape 2000x2000x3") as info:
        run_isolated(decode_file, [request], [bomb.name], limits=limits)
    assert info.value.limit == "pixels"


def test_a_pickle_from_the_child_is_refused_and_never_run(tmp_path: Path) -> None:
    proof = tmp_path / "proof"
    receiver, sender = Pipe(duplex=False)
    sender.send(("done", 0, Pickled(proof)))  # what the old child sent: a pickle
    with pytest.raises(ValueError):
        decode_message(receiver, max_array_bytes=1 << 20)
    assert not proof.exists()
    # an object array is refused on either side
    with pytest.raises(TypeError):
        send_message(sender, "done", 0, np.array([Pickled(proof)], dtype=object))
    header = {"kind": "done", "index": 0, "payload": {"array": 0}}
    header["arrays"] = [{"dtype": "|O", "shape": [1]}]
    sender.send_bytes(json.dumps(header).encode())
    sender.send_bytes(b"\0" * 8)
    with pytest.raises(ValueError, match="refused"):
        decode_message(receiver, max_array_bytes=1 << 20)
    # an array longer than allowed is refused before it is read
    send_message(sender, "done", 0, np.zeros(1000))
    with pytest.raises(OSError):
        decode_message(receiver, max_array_bytes=100)
    assert not proof.exists()


def test_a_frame_comes_back_whole() -> None:
    receiver, sender = Pipe(duplex=False)
    frame = Frame(
        "a.dng",
        np.arange(12.0).reshape(2, 2, 3),
        0.25,
        (0.1, 0.2, 0.3),
        {"make": "X", "sensor": [4, 2], "iso": np.int64(100)},
        {"region": {"kind": "crop", "crop": [1.0, 2.0, 3.0, 4.0]}, "notes": []},
        ground_truth=np.ones((2, 2, 3), dtype=np.float32),
        channel_gains=(2.0, 1.0, 1.5),
    )
    send_message(sender, "done", 3, frame)
    kind, index, back = decode_message(receiver, max_array_bytes=1 << 20)
    assert (kind, index) == ("done", 3) and isinstance(back, Frame)
    np.testing.assert_array_equal(back.data, frame.data)
    assert back.ground_truth is not None and back.ground_truth.dtype == np.float32
    assert back.saturated_fraction == (0.1, 0.2, 0.3) and back.channel_gains == (2.0, 1.0, 1.5)
    assert back.camera == {"make": "X", "sensor": [4, 2], "iso": 100}
    assert back.info == frame.info
    back.data[0, 0, 0] = -1.0  # writable, not a view of the message


def test_a_child_without_its_memory_limit_decodes_nothing(tmp_path: Path) -> None:
    """A limit that cannot be set (no valid address space from it): the child stops.

    The old child went on without a limit whenever setting it failed, and a
    negative limit, which the kernel reads as a huge one, was no limit.
    """
    good = tmp_path / "good.npz"
    np.savez(good, capture=np.ones((16, 20, 3)))
    request = DecodeRequest(path=str(good), region=Region(), grid=(16, 20))
    (frame,) = run_isolated(decode_file, [request], [good.name])
    assert frame.data.shape == (16, 20, 3)
    with pytest.raises(IsolationError, match="refused to run: cannot limit"):
        run_isolated(
            decode_file, [request], [good.name], limits=DecodeLimits(memory_bytes=-(1 << 62))
        )
    assert not issubclass(IsolationError, InputError)  # not the file's fault: a 500
    assert os.path.exists(good)
