"""The reference firmware's C parser, pulse mapping and failsafe, compiled with gcc and tested
against the Python encoder; and the Arduino sketch built against stub Arduino headers."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import firmware_bridge
from firmware_bridge import protocol as P

FIRMWARE = Path(firmware_bridge.__file__).resolve().parent / "firmware"
C_SOURCES = ["host_test.c", "trr_proto.c", "trr_servo.c"]
WARNINGS = ["-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-Wshadow", "-Wconversion"]
FW_MAX_JOINTS = 16  # TRR_MAX_JOINTS in trr_proto.h
SAFE_PULSES = [600] * 15

GCC = shutil.which("gcc")
GXX = shutil.which("g++")


def _sanitizer_flags(tmp: Path) -> list[str]:
    """-fsanitize=address,undefined when this gcc can link it, else nothing."""
    probe = tmp / "probe.c"
    probe.write_text("int main(void) { return 0; }\n")
    flags = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all"]
    result = subprocess.run(
        [GCC, *flags, str(probe), "-o", str(tmp / "probe")],
        capture_output=True,
        timeout=60,
    )
    return flags if result.returncode == 0 else []


def _build(tmp_path_factory, name: str, *defines: str) -> Path:
    if GCC is None:
        pytest.skip("gcc is not installed: cannot build the firmware host test harness")
    tmp = tmp_path_factory.mktemp(name)
    exe = tmp / "host_test"
    cmd = [
        GCC,
        *WARNINGS,
        *_sanitizer_flags(tmp),
        *defines,
        "-O1",
        "-g",
        *[str(FIRMWARE / s) for s in C_SOURCES],
        "-o",
        str(exe),
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, f"firmware build failed:\n{result.stderr}"
    return exe


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    """The host harness as the sketch builds it (at most 16 joints per frame)."""
    return _build(tmp_path_factory, "firmware")


@pytest.fixture(scope="module")
def wide_harness(tmp_path_factory):
    """The harness built for the protocol's 255 joints: frames long enough for COBS 0xFF."""
    return _build(tmp_path_factory, "firmware255", "-DTRR_MAX_JOINTS=255u")


def run(exe: Path, script: str | bytes, *args: str) -> list[str]:
    data = script if isinstance(script, bytes) else script.encode()
    result = subprocess.run(
        [str(exe), *args], input=data, capture_output=True, timeout=30, check=False
    )
    assert result.returncode == 0, result.stderr.decode(errors="replace")
    return result.stdout.decode().splitlines()


def hexline(frame: bytes) -> str:
    return "H " + frame.hex(" ")


def targets(seq: int, cdeg) -> bytes:
    return P.encode_frame(P.MSG_JOINT_TARGETS, seq, np.asarray(cdeg, dtype=np.int64))


def ref_pulse(joint: int, cdeg: int) -> int:
    """trr_servo_pulse_for with the default calibration, in Python."""
    lo = 10000 if joint == 0 else 9000
    a = min(max(cdeg, lo), 18000)
    num = (18000 - a) * 1800
    span = 18000 - lo
    q = (num + span // 2) // span
    return min(max(600 + q, 600), 2400)


def pulses_line(cdeg) -> str:
    return "PULSES " + ",".join(str(ref_pulse(j, int(c))) for j, c in enumerate(cdeg))


def msg_line(m: P.Message) -> str:
    joints = ",".join(str(v) for v in m.joints_centideg)
    line = f"MSG type={m.msg_type} seq={m.seq} n={len(m.joints_centideg)} joints={joints}"
    if m.version == 2:
        line += f" v=2 host={m.host_ms}"
    return line


# ----------------------------------------------------------------------------- frames


def test_valid_frames_decode_and_drive_the_servos(harness):
    cdeg = [18000 - 500 * j for j in range(15)]
    script = "\n".join(
        [
            "T 0",
            hexline(targets(0, cdeg)),
            hexline(P.encode_frame(P.MSG_HEARTBEAT, 1)),
            hexline(P.encode_frame(P.MSG_SAFE_POSE, 2)),
        ]
    )
    out = run(harness, script)
    assert out == [
        "PULSES " + ",".join(map(str, SAFE_PULSES)),  # starts in the safe pose
        msg_line(P.decode_frame(targets(0, cdeg))),
        pulses_line(cdeg),
        "MSG type=2 seq=1 n=0 joints=",
        "MSG type=3 seq=2 n=0 joints=",
        "SAFE command",
        "PULSES " + ",".join(map(str, SAFE_PULSES)),
        "STATS ok=3 bad=0 gaps=0 failsafe=0 rejected=0 stale=0",
    ]


def test_firmware_clamps_to_its_own_limits(harness):
    cdeg = [-32768, 32767, 0, 9000, 8999, 18001, 12345, 13500, 17999, 9001, 30000, -1, 1]
    cdeg += [15000, 16000]
    out = run(harness, hexline(targets(5, cdeg)))
    assert out[2] == pulses_line(cdeg)
    pulses = [int(v) for v in out[2].split()[1].split(",")]
    assert min(pulses) >= 600 and max(pulses) <= 2400
    assert pulses[0] == 2400 and pulses[1] == 600  # below/above the thumb CMC limits
    assert pulses[6] == ref_pulse(6, 12345)


def test_corrupted_truncated_and_bad_crc_frames_are_rejected(harness):
    good = targets(1, [17000] * 15)
    flipped = bytearray(good)
    flipped[10] ^= 0x01
    truncated = good[:12] + b"\x00"
    payload = bytearray(P.build_payload(P.MSG_JOINT_TARGETS, 2, [17000] * 15))
    payload[-1] ^= 0xFF  # wrong CRC, valid COBS
    wrong_crc = P.cobs_encode(bytes(payload)) + b"\x00"

    def resealed(body: bytes) -> bytes:
        return P.cobs_encode(body + P.crc16_ccitt_false(body).to_bytes(2, "little")) + b"\x00"

    version3 = resealed(bytes([3, 1, 3, 0, 0]))
    unknown_type = resealed(bytes([1, 9, 3, 0, 0]))
    bad_length = resealed(bytes([1, 1, 3, 0, 2, 0x10, 0x27]))
    heartbeat_with_joints = resealed(bytes([1, 2, 3, 0, 1, 0x10, 0x27]))
    short = P.cobs_encode(b"\x01\x02\x03") + b"\x00"
    bad_cobs = b"\x05\x01\x02\x00"
    overflow = b"\x11" * 100 + b"\x00"
    script = "\n".join(
        hexline(f)
        for f in (
            bytes(flipped),
            truncated,
            wrong_crc,
            version3,
            unknown_type,
            bad_length,
            heartbeat_with_joints,
            short,
            bad_cobs,
            overflow,
            good,
        )
    )
    out = run(harness, script)
    errors = [line for line in out if line.startswith("ERR")]
    assert errors == [
        "ERR crc",
        "ERR cobs",
        "ERR crc",
        "ERR version",
        "ERR type",
        "ERR length",
        "ERR length",
        "ERR short",
        "ERR cobs",
        "ERR overflow",
    ]
    assert msg_line(P.decode_frame(good)) in out
    assert out[-1] == "STATS ok=1 bad=10 gaps=0 failsafe=0 rejected=0 stale=0"
    # the Python reader agrees frame by frame
    reader = P.FrameReader(max_joints=FW_MAX_JOINTS, versions=(1, 2))
    stream = b"".join(bytes.fromhex(line[2:]) for line in script.splitlines())
    kinds = [e.kind for e in reader.feed_events(stream) if isinstance(e, P.FrameError)]
    assert ["ERR " + k for k in kinds] == errors


# ----------------------------------------------------------------------------- failsafe


def test_timeout_goes_to_safe_pose_and_heartbeats_keep_it_alive(harness):
    flexed = [10000] * 15
    script = "\n".join(
        [
            "T 1000",
            hexline(targets(0, flexed)),
            "T 1100",
            "T 1249",  # 249 ms of silence: still holding
            hexline(P.encode_frame(P.MSG_HEARTBEAT, 1)),  # at 1249: restarts the timer
            "T 1400",
            "T 1498",
            "T 1499",  # 250 ms after the heartbeat
            "T 1600",
            hexline(P.encode_frame(P.MSG_HEARTBEAT, 2)),  # a heartbeat does not resume
            hexline(targets(3, flexed)),  # new targets do
            "T 1849",
            "T 1850",
        ]
    )
    out = run(harness, script)
    flexed_pulses = pulses_line(flexed)
    safe = "PULSES " + ",".join(map(str, SAFE_PULSES))
    assert out == [
        safe,
        msg_line(P.decode_frame(targets(0, flexed))),
        flexed_pulses,
        "MSG type=2 seq=1 n=0 joints=",
        "SAFE timeout t=1499",
        safe,
        "MSG type=2 seq=2 n=0 joints=",
        msg_line(P.decode_frame(targets(3, flexed))),
        flexed_pulses,
        "SAFE timeout t=1850",
        safe,
        "STATS ok=4 bad=0 gaps=0 failsafe=2 rejected=0 stale=0",
    ]


def test_invalid_frames_do_not_keep_the_hand_alive(harness):
    good = targets(0, [12000] * 15)
    bad = bytearray(targets(1, [12000] * 15))
    bad[5] ^= 0x04
    wrong_count = targets(2, [12000] * 14)
    script = "\n".join(
        ["T 0", hexline(good), "T 200", hexline(bytes(bad)), hexline(wrong_count), "T 250"]
    )
    out = run(harness, script)
    assert "ERR crc" in out and "REJECT n=14 expected=15" in out
    assert "SAFE timeout t=250" in out
    assert out[-1] == "STATS ok=2 bad=1 gaps=1 failsafe=1 rejected=1 stale=0"


def test_millis_wraparound_does_not_break_the_timer(harness):
    start = 2**32 - 100
    script = "\n".join([f"T {start}", hexline(targets(0, [12000] * 15)), "T 100", "T 149", "T 150"])
    out = run(harness, script)
    assert [line for line in out if line.startswith("SAFE")] == ["SAFE timeout t=150"]


# ----------------------------------------------------------------------------- sequence


def test_sequence_wrap_is_not_a_gap(harness):
    frames = [targets(s, [15000] * 15) for s in (65533, 65534, 65535, 0, 1)]
    out = run(harness, "\n".join(hexline(f) for f in frames))
    assert [line.split()[2] for line in out if line.startswith("MSG")] == [
        "seq=65533",
        "seq=65534",
        "seq=65535",
        "seq=0",
        "seq=1",
    ]
    assert out[-1].startswith("STATS ok=5 bad=0 gaps=0")
    out = run(harness, "\n".join(hexline(targets(s, [15000] * 15)) for s in (65535, 1)))
    assert out[-1].startswith("STATS ok=2 bad=0 gaps=1")


# ----------------------------------------------------------------------------- differential


frame_st = st.one_of(
    st.tuples(
        st.just(P.MSG_JOINT_TARGETS),
        st.integers(0, 0xFFFF),
        st.lists(st.integers(-32768, 32767), max_size=FW_MAX_JOINTS),
    ),
    st.tuples(
        st.sampled_from([P.MSG_HEARTBEAT, P.MSG_SAFE_POSE]), st.integers(0, 0xFFFF), st.none()
    ),
).map(lambda f: P.encode_frame(*f))
frame_v2_st = st.one_of(
    st.tuples(
        st.just(P.MSG_JOINT_TARGETS),
        st.integers(0, 0xFFFF),
        st.integers(0, 0xFFFFFFFF),
        st.lists(st.integers(-32768, 32767), max_size=FW_MAX_JOINTS),
    ),
    st.tuples(
        st.sampled_from([P.MSG_HEARTBEAT, P.MSG_SAFE_POSE, P.MSG_HELLO, P.MSG_RESYNC]),
        st.integers(0, 0xFFFF),
        st.integers(0, 0xFFFFFFFF),
        st.none(),
    ),
).map(lambda f: P.encode_frame_v2(*f))
any_frame_st = st.one_of(frame_st, frame_v2_st)
chunk_st = st.one_of(
    any_frame_st,
    st.binary(min_size=1, max_size=60),  # line noise, may contain delimiters
    st.tuples(any_frame_st, st.integers(0, 50), st.integers(1, 255)).map(
        lambda t: _corrupt(t[0], t[1], t[2])
    ),
)


def _corrupt(frame: bytes, pos: int, flip: int) -> bytes:
    b = bytearray(frame)
    b[pos % (len(b) - 1)] ^= flip
    return bytes(b)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(chunk_st, min_size=1, max_size=12))
def test_c_parser_agrees_with_python_on_random_streams(harness, chunks):
    stream = b"".join(chunks) + b"\x00"
    out = run(harness, stream, "--raw")
    got = [line for line in out if line.startswith(("MSG", "ERR"))]
    reader = P.FrameReader(max_joints=FW_MAX_JOINTS, versions=(1, 2))
    expected = [
        msg_line(e) if isinstance(e, P.Message) else f"ERR {e.kind}"
        for e in reader.feed_events(stream)
    ]
    assert got == expected
    assert out[-1].startswith(
        f"STATS ok={reader.frames_ok} bad={reader.bad_frames} gaps={reader.seq_gaps} "
    )


@pytest.mark.parametrize("n_joints", [120, 126, 127, 128, 200, 255])
def test_long_frames_with_full_cobs_blocks(wide_harness, n_joints):
    """Runs of 254 non-zero bytes (COBS code 0xFF) decode the same in C and Python."""
    frames = [
        targets(0x0101, [0x0101] * n_joints),  # no zero byte at all in the payload
        targets(0x0202, [0x0101] * (n_joints - 1) + [0]),
        targets(0x0303, [-1] * n_joints),
    ]
    longest_run = max(len(run) for f in frames for run in P.cobs_decode(f[:-1]).split(b"\x00"))
    assert (longest_run >= 254) == (n_joints >= 126)  # a full block, code 0xFF
    stream = b"".join(frames) + b"\x7f" * 600 + b"\x00"
    out = run(wide_harness, stream, "--raw")
    reader = P.FrameReader(versions=(1, 2))
    expected = [
        msg_line(e) if isinstance(e, P.Message) else f"ERR {e.kind}"
        for e in reader.feed_events(stream)
    ]
    assert [line for line in out if line.startswith(("MSG", "ERR"))] == expected
    assert expected[-1] == "ERR overflow" and len(expected) == 4


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.one_of(
        st.binary(min_size=0, max_size=700),
        st.integers(250, 600).map(lambda n: bytes((i % 255) + 1 for i in range(n))),
    )
)
def test_c_cobs_encoder_matches_python(harness, data):
    out = run(harness, data, "--cobs-encode")
    assert out == [P.cobs_encode(data).hex()]


# ----------------------------------------------------------------------------- the sketch

ARDUINO_H = """#pragma once
#include <stddef.h>
#include <stdint.h>
unsigned long millis(void);
void delay(unsigned long ms);
class HardwareSerial {
public:
    void begin(unsigned long baud);
    int available();
    int read();
    size_t write(const uint8_t *buf, size_t n);
};
extern HardwareSerial Serial;
"""

WIRE_H = """#pragma once
#include <stddef.h>
#include <stdint.h>
class TwoWire {
public:
    void begin();
    void beginTransmission(uint8_t address);
    size_t write(uint8_t value);
    uint8_t endTransmission();
};
extern TwoWire Wire;
"""

SIM_MAIN = r"""
// Runs the sketch with a scripted serial port and clock, and a PCA9685 register model.
#include <Arduino.h>
#include <Wire.h>
#include <cctype>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>

void setup(void);
void loop(void);

static unsigned long now_ms = 0;
static std::string rx;
static size_t rx_pos = 0;
static uint8_t regs[256];
static uint8_t reg_ptr = 0;
static bool addressed = false, first_byte = false;
static unsigned long baud_set = 0;

unsigned long millis(void) { return now_ms; }
void delay(unsigned long ms) { now_ms += ms; }
HardwareSerial Serial;
void HardwareSerial::begin(unsigned long baud) { baud_set = baud; }
int HardwareSerial::available() { return (int)(rx.size() - rx_pos); }
int HardwareSerial::read() { return rx_pos < rx.size() ? (uint8_t)rx[rx_pos++] : -1; }
static std::string tx;
size_t HardwareSerial::write(const uint8_t *buf, size_t n) {
    tx.append((const char *)buf, n);
    return n;
}
TwoWire Wire;
void TwoWire::begin() {}
void TwoWire::beginTransmission(uint8_t address) { addressed = address == 0x40; first_byte = true; }
size_t TwoWire::write(uint8_t value) {
    if (!addressed) return 0;
    if (first_byte) { reg_ptr = value; first_byte = false; return 1; }
    regs[reg_ptr] = value;
    if (regs[0x00] & 0x20) reg_ptr++;  // auto-increment
    return 1;
}
uint8_t TwoWire::endTransmission() { return 0; }

int main() {
    char line[8192];
    setup();
    std::printf("BAUD %lu PRESCALE %u\n", baud_set, (unsigned)regs[0xFE]);
    while (std::fgets(line, sizeof line, stdin)) {
        if (line[0] == 'T') { now_ms = std::strtoul(line + 1, nullptr, 10); loop(); }
        else if (line[0] == 'H') {
            int hi = -1;
            for (char *p = line + 1; *p; ++p) {
                if (!std::isxdigit((unsigned char)*p)) continue;
                int v = std::isdigit((unsigned char)*p) ? *p - '0' : std::tolower(*p) - 'a' + 10;
                if (hi < 0) hi = v; else { rx.push_back((char)(hi * 16 + v)); hi = -1; }
            }
            loop();
        } else if (line[0] == 'R') {  // what the sketch sent back, then forget it
            std::printf("TX ");
            for (unsigned char c : tx) std::printf("%02x", c);
            std::printf("\n");
            tx.clear();
        } else if (line[0] == 'P') {
            std::printf("OFF");
            for (int ch = 0; ch < 15; ++ch) {
                int base = 0x06 + 4 * ch;
                std::printf(" %d", regs[base + 2] | (regs[base + 3] << 8));
            }
            std::printf("\n");
        }
    }
    return 0;
}
"""


def test_sketch_builds_and_drives_the_pca9685(tmp_path):
    if GCC is None or GXX is None:
        pytest.skip("gcc/g++ are not installed: cannot build the sketch against stub headers")
    (tmp_path / "Arduino.h").write_text(ARDUINO_H)
    (tmp_path / "Wire.h").write_text(WIRE_H)
    (tmp_path / "sim_main.cpp").write_text(SIM_MAIN)
    objs = []
    for src in ("trr_proto.c", "trr_servo.c"):
        obj = tmp_path / (src + ".o")
        subprocess.run(
            [GCC, *WARNINGS, "-c", str(FIRMWARE / src), "-o", str(obj)], check=True, timeout=60
        )
        objs.append(str(obj))
    sketch = subprocess.run(
        [GXX, "-std=c++11", "-Wall", "-Wextra", "-Werror", "-DARDUINO=10819",
         f"-I{tmp_path}", f"-I{FIRMWARE}", "-x", "c++", "-c", str(FIRMWARE / "trr_hand.ino"),
         "-o", str(tmp_path / "sketch.o")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert sketch.returncode == 0, sketch.stderr
    # host_test.c must compile to nothing under the Arduino toolchain (it sits in the sketch)
    empty = subprocess.run(
        [GCC, *WARNINGS, "-Wno-pedantic", "-DARDUINO=10819", "-c",
         str(FIRMWARE / "host_test.c"), "-o", str(tmp_path / "host_test.o")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert empty.returncode == 0, empty.stderr
    sim = tmp_path / "sim"
    subprocess.run(
        [GXX, "-std=c++11", "-Wall", "-Wextra", "-Werror", f"-I{tmp_path}", f"-I{FIRMWARE}",
         str(tmp_path / "sim_main.cpp"), str(tmp_path / "sketch.o"), *objs, "-o", str(sim)],
        check=True, timeout=60,
    )  # fmt: skip
    cdeg = [9000 + 600 * j for j in range(15)]
    v2 = P.encode_frame_v2(P.MSG_JOINT_TARGETS, 7, 123456, cdeg)
    script = "\n".join(["P", "T 10", hexline(targets(0, cdeg)), "P", "T 300", "P", "R",
                        "T 400", hexline(v2), "R"]) + "\n"
    out = run(sim, script)

    def ticks(pulses):
        return "OFF " + " ".join(str(p * 4096 // 20000) for p in pulses)

    assert out[0] == "BAUD 115200 PRESCALE 121"
    assert out[1] == ticks(SAFE_PULSES)
    assert out[2] == ticks([ref_pulse(j, c) for j, c in enumerate(cdeg)])
    assert out[3] == ticks(SAFE_PULSES)  # 250 ms without a frame
    assert out[4] == "TX "  # v1 frames are not answered
    (answer,) = P.AnswerReader().feed(bytes.fromhex(out[5][3:]))  # a v2 frame is
    assert (answer.seq, answer.result_name, answer.state_name) == (7, "accepted", "tracking")


# ----------------------------------------------------------------------------- protocol v2


def v2(msg_type: int, seq: int, host_ms: int, cdeg=None) -> str:
    return hexline(P.encode_frame_v2(msg_type, seq, host_ms, cdeg))


def answers(out: list[str]) -> list[P.Answer]:
    return [P.decode_answer(P.cobs_decode(bytes.fromhex(line[7:])[:-1]))
            for line in out if line.startswith("ANSWER ")]


def test_v2_frames_are_answered_with_result_and_state(harness):
    flexed = [12000] * 15
    script = "\n".join([
        "T 1000", v2(P.MSG_HELLO, 0, 50_000),
        v2(P.MSG_JOINT_TARGETS, 1, 50_001, flexed),
        v2(P.MSG_HEARTBEAT, 2, 50_002),
        v2(P.MSG_JOINT_TARGETS, 3, 50_003, flexed[:14]),  # a joint count it does not drive
        "T 1400",  # failsafe
        v2(P.MSG_HELLO, 4, 50_400),  # a hello does not restart the timer or move the hand
        v2(P.MSG_SAFE_POSE, 5, 50_401),
        hexline(targets(6, flexed)),  # v1 still works, unanswered
    ])
    out = run(harness, script)
    got = [(a.seq, a.result_name, a.state_name, a.present_centideg) for a in answers(out)]
    assert got == [
        (0, "accepted", "safe_pose", ()),
        (1, "accepted", "tracking", ()),
        (2, "accepted", "tracking", ()),
        (3, "rejected", "tracking", ()),
        (4, "accepted", "failsafe", ()),
        (5, "accepted", "safe_pose", ()),
    ]
    assert "SAFE timeout t=1400" in out
    assert out.count(pulses_line(flexed)) == 2  # the v2 targets and the v1 targets
    assert out[-1] == "STATS ok=7 bad=0 gaps=0 failsafe=1 rejected=1 stale=0"


def test_v2_refuses_stale_frames_after_a_stall_and_tracks_fresh_ones(harness):
    """The hand stops reading at 1040 ms and reads its backlog at 5000 ms: the backlog's
    targets and heartbeat are refused (answered "stale"), they do not move the hand nor feed
    the failsafe; a safe pose in it is obeyed; the fresh frames after it are tracked."""
    old, new = [11000] * 15, [15000] * 15
    lines = ["T 1000", v2(P.MSG_HELLO, 0, 7000)]  # host clock 6000 ms behind the hand's
    for k in range(1, 3):
        lines += [f"T {1000 + 20 * k}", v2(P.MSG_JOINT_TARGETS, k, 7000 + 20 * k, old)]
    lines += ["T 1300", "T 5000"]  # the failsafe trips meanwhile
    backlog = [v2(P.MSG_JOINT_TARGETS, 3, 7060, [13000] * 15), v2(P.MSG_HEARTBEAT, 4, 7080),
               v2(P.MSG_JOINT_TARGETS, 5, 7500, [13000] * 15), v2(P.MSG_SAFE_POSE, 6, 8000),
               v2(P.MSG_JOINT_TARGETS, 7, 10_700, [13000] * 15)]  # 300 ms old
    lines += backlog + [v2(P.MSG_JOINT_TARGETS, 8, 10_990, new), "T 5020",
                        v2(P.MSG_JOINT_TARGETS, 9, 11_019, new)]
    out = run(harness, "\n".join(lines))
    got = [(a.seq, a.result_name, a.state_name) for a in answers(out)]
    assert got == [
        (0, "accepted", "safe_pose"),
        (1, "accepted", "tracking"),
        (2, "accepted", "tracking"),
        (3, "stale", "failsafe"),
        (4, "stale", "failsafe"),
        (5, "stale", "failsafe"),
        (6, "accepted", "safe_pose"),  # a safe pose is obeyed however old
        (7, "stale", "safe_pose"),
        (8, "accepted", "tracking"),
        (9, "accepted", "tracking"),
    ]
    assert [line for line in out if line.startswith("STALE")] == [
        "STALE seq=3", "STALE seq=4", "STALE seq=5", "STALE seq=7"]
    assert pulses_line([13000] * 15) not in out  # the refused targets never moved a joint
    assert out[-1] == "STATS ok=10 bad=0 gaps=0 failsafe=1 rejected=0 stale=4"


def test_v2_baseline_follows_drift_and_resync(harness):
    """A hand clock 0.5 % fast: the excess grows 5 ms a second and the baseline follows (it
    may rise 10 ms a second). A host whose clock jumped back 1 s looks stale until its resync."""
    pose = [15000] * 15
    lines = ["T 0", v2(P.MSG_HELLO, 0, 0)]
    seq = 1
    for k in range(1, 121):  # 60 s, a frame every 500 ms
        rx = 500 * k
        lines += [f"T {rx}", v2(P.MSG_HEARTBEAT if k % 2 else P.MSG_JOINT_TARGETS, seq,
                                int(rx / 1.005), None if k % 2 else pose)]
        seq += 1
    lines += ["T 60100", v2(P.MSG_JOINT_TARGETS, seq, 58_700, pose),  # clock 1 s back
              v2(P.MSG_RESYNC, seq + 1, 58_700), v2(P.MSG_JOINT_TARGETS, seq + 2, 58_701, pose)]
    out = run(harness, "\n".join(lines))
    res = [a.result_name for a in answers(out)]
    assert res[:121] == ["accepted"] * 121  # 300 ms of drift over a minute, never stale
    assert res[121:] == ["stale", "accepted", "accepted"]


def test_the_pty_hand_refuses_exactly_what_the_firmware_refuses(harness, pty_hand_cls):
    """The emulator's StaleGate and trr_servo_fresh agree on random clocks."""
    import importlib

    gate_cls = importlib.import_module(pty_hand_cls.__module__).StaleGate
    rng = np.random.default_rng(5)
    gate = gate_cls()
    rx, host = 2**32 - 3000, 10_000  # both clocks wrap during the run
    lines, expected = [], []
    for seq in range(400):
        rx = (rx + int(rng.integers(0, 400))) & 0xFFFFFFFF
        host = (host + int(rng.integers(0, 400))) & 0xFFFFFFFF
        resync = rng.random() < 0.03
        kind = P.MSG_RESYNC if resync else P.MSG_HEARTBEAT
        lines += [f"T {rx}", v2(kind, seq, host)]
        fresh = gate.fresh(host, rx, resync=resync)
        expected.append("accepted" if fresh or resync else "stale")
    out = run(harness, "\n".join(lines))
    got = [a.result_name for a in answers(out)]
    assert got == expected
    assert 20 < expected.count("stale") < 380  # both outcomes were exercised
