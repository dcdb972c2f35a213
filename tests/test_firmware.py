"""Jaw-valve firmware: the protocol header's host unit tests, the real sketch run under a host shim
for each board (watchdogs, non-blocking replies), Cortex-M4 compile checks, the sketch's refusal of
reset baud rates, and byte-for-byte agreement of the Python fake board with the header."""
from __future__ import annotations

import random
import shutil
import subprocess
from pathlib import Path

import pytest

from diffusion_policy.env.real.fake_arduino import JawProtocol

pytestmark = pytest.mark.realtime  # wall-clock deadlines: `make test` runs these alone (pytest.ini)

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware" / "jaw_valves"
TEST_DIR = FIRMWARE / "test"
GXX = shutil.which("g++")
ARM_GXX = shutil.which("arm-none-eabi-g++")
CXXFLAGS = ["-std=c++17", "-O1", "-Wall", "-Wextra", "-Werror"]

needs_gxx = pytest.mark.skipif(GXX is None, reason="g++ not installed (apt-get install g++)")


def _build(tmp_dir: Path, name: str, sources: list[Path], extra: list[str] = ()) -> Path:
    exe = tmp_dir / name
    cmd = [GXX, *CXXFLAGS, *extra, *map(str, sources), "-o", str(exe)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 0, f"{' '.join(cmd)}\n{res.stderr}"
    return exe


@pytest.fixture(scope="module")
def script_runner(tmp_path_factory) -> Path:
    if GXX is None:
        pytest.skip("g++ not installed (apt-get install g++)")
    return _build(tmp_path_factory.mktemp("fw"), "jaw_script", [TEST_DIR / "jaw_script.cpp"])


@needs_gxx
def test_protocol_header_unit_tests(tmp_path):
    exe = _build(tmp_path, "test_jaw_protocol", [TEST_DIR / "test_jaw_protocol.cpp"])
    res = subprocess.run([exe], capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "0 failures" in res.stdout


# The two boards as the core builds them (boards.txt build.defines): the WiFi board's NO_USB makes
# Serial the UART to its USB bridge instead of USB CDC.
BOARDS = {"minima": ["-DARDUINO_UNOR4_MINIMA"], "wifi": ["-DARDUINO_UNOR4_WIFI", "-DNO_USB"]}


@needs_gxx
@pytest.mark.parametrize("board", sorted(BOARDS))
def test_sketch_under_host_shim(tmp_path, board):
    """Pins, protocol watchdog, replies that never stall loop(), the MCU watchdog's resets."""
    exe = _build(tmp_path, "test_sketch", [TEST_DIR / "test_sketch.cpp"],
                 ["-I", str(TEST_DIR / "arduino_shim"), *BOARDS[board]])
    res = subprocess.run([exe], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    assert " 0 failures" in res.stdout


@needs_gxx
@pytest.mark.parametrize("baud", [1200, 2400])
def test_sketch_refuses_reset_baud_rate(tmp_path, baud):
    sketch = (FIRMWARE / "jaw_valves.ino").read_text()
    setting = "const unsigned long SERIAL_BAUD = 115200;"
    assert setting in sketch
    copy = tmp_path / "jaw_valves.cpp"
    copy.write_text(sketch.replace(setting, f"const unsigned long SERIAL_BAUD = {baud};"))
    cmd = [GXX, *CXXFLAGS, "-fsyntax-only", "-I", str(TEST_DIR / "arduino_shim"),
           "-I", str(FIRMWARE), str(copy)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode != 0, f"the sketch compiled with SERIAL_BAUD = {baud}"
    assert "SERIAL_BAUD" in res.stderr and "use 115200" in res.stderr, res.stderr


@pytest.mark.skipif(ARM_GXX is None,
                    reason="arm-none-eabi-g++ not installed (scripts/install_system_deps.sh "
                           "installs it: apt-get install gcc-arm-none-eabi "
                           "libnewlib-arm-none-eabi)")
@pytest.mark.parametrize("board", sorted(BOARDS))
def test_sketch_compiles_for_cortex_m4(tmp_path, board):
    """The sketch and header with the core's flags, against declarations of the core's API."""
    flags = ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16",
             "-std=gnu++17", "-Os", "-fno-exceptions", "-fno-rtti", "-fsigned-char",
             "-Wall", "-Wextra", "-Werror", *BOARDS[board]]
    cmd = [ARM_GXX, *flags, "-I", str(TEST_DIR / "arm_core"), "-c", str(TEST_DIR / "arm_check.cpp"),
           "-o", str(tmp_path / "a.o")]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


def _python_replay(script: list[tuple[int, bytes]], safe_state: str, watchdog_ms: int) -> list[str]:
    """The same output format as test/jaw_script.cpp, produced by the Python fake's protocol."""
    proto = JawProtocol(safe_state, watchdog_ms)
    out = [f"0 {proto.banner().rstrip()}"]
    for t, data in script:
        notice = proto.tick(t)
        if notice:
            out.append(f"{t} {notice.rstrip()}")
        out += [f"{t} {r.rstrip()}" for r in proto.feed(data, t)]
        out.append(f"{t} = {proto.left} {proto.right} {proto.mode}")
    return out


def _cpp_replay(exe: Path, script: list[tuple[int, bytes]], safe_state: str,
                watchdog_ms: int) -> list[str]:
    text = "".join(f"{t} {data.hex()}\n" for t, data in script)
    res = subprocess.run([exe, safe_state, str(watchdog_ms)], input=text, capture_output=True,
                         text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    return res.stdout.splitlines()


SCRIPTED = [
    (0, b"V\n"), (5, b"S\n"), (10, b"J 1 0 1\n"), (60, b"H 2\n"), (100, b"J 1 1 00042\r\n"),
    (150, b"j 1 1 3\n"), (151, b"J 1 1\n"), (152, b"J 1 1 65536\n"), (153, b"X\n"),
    (154, b"J 0 0 1 2 3 4 5 6\n"), (155, b"\0J 0 0 9\n"), (156, b"J 0 0 7" + b" " * 26 + b"\n"),
    (157, b"\t J\t0 1  8 \n"), (158, b"\n\r\n   \n"), (700, b""), (800, b"H 9\n"),
    (810, b"S\n"), (820, b"J 0 0 10\n"), (1400, b""), (1500, b"J 1 "), (1501, b"1 11\n"),
    (1502, b"J" * 100 + b"\n"), (1503, b"S\n"), (4294967000, b"J 1 0 12\n"),
    (4294967295, b"H 13\n"), (200, b"H 14\n"), (900, b""),
]


def _fuzz_script(seed: int, n: int = 400) -> list[tuple[int, bytes]]:
    rng = random.Random(seed)
    words = [b"J", b"H", b"S", b"V", b"0", b"1", b"2", b"65535", b"65536", b"007", b"x", b"\t",
             b" ", b"  ", b"\r", b"\n", b"\0", b"\xff", b"JJ", b"123456"]
    t, script = 0, []
    for _ in range(n):
        t = (t + rng.choice([0, 1, 7, 50, 120, 499, 500, 501, 900])) & 0xFFFFFFFF
        if rng.random() < 0.5:  # a well-formed line, so RUN/SAFE transitions are exercised
            data = rng.choice([f"J {rng.randint(0, 1)} {rng.randint(0, 1)} {rng.randint(0, 70000)}",
                               f"H {rng.randint(0, 99)}", "S", "V"]).encode() + b"\n"
        else:
            data = b"".join(rng.choice(words) for _ in range(rng.randint(0, 40)))
        script.append((t, data))
    return script


@pytest.mark.parametrize("safe_state,watchdog_ms", [("HOLD", 500), ("OPEN", 100), ("CLOSE", 250)])
def test_python_fake_matches_firmware_header(script_runner, safe_state, watchdog_ms):
    for script in (SCRIPTED, _fuzz_script(1), _fuzz_script(2)):
        want = _cpp_replay(script_runner, script, safe_state, watchdog_ms)
        got = _python_replay(script, safe_state, watchdog_ms)
        assert len(want) > len(script)
        for i, (w, g) in enumerate(zip(want, got)):
            assert w == g, f"line {i}: C++ {w!r} vs Python {g!r}"
        assert len(want) == len(got)


def test_python_fake_replies_to_the_documented_exchange():
    """The README's example exchange, checked without a compiler."""
    proto = JawProtocol()
    assert proto.banner() == "JAWS fw=1.0.0 proto=1 safe=HOLD wd_ms=500\n"
    assert proto.feed(b"J 1 0 7\n", 0) == ["OK 1 0 7\n"]
    assert proto.feed(b"H 8\n", 100) == ["HB 8 1 0 RUN 0\n"]
    assert proto.tick(601) == "WD 1 0 1\n"
    assert proto.feed(b"S\n", 700) == ["ST 1 0 SAFE 1 700\n"]
    assert proto.feed(b"nonsense\n", 700) == ["ERR CMD\n"]
