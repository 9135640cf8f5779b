#!/usr/bin/env bash
# The device side proven on the Raspberry Pi's CPU without a Pi: a Debian arm64 root run
# under user-mode emulation of a Cortex-A76 (the Pi 5's core) installs the device side from
# aarch64 wheels, runs every device command, and replays recordings to the same angles as the
# x86 host (max |diff| at most 1e-3 degrees); the bundle's int8 model is replayed too and must
# stay within INT8_BOUND_DEG of the float model on aarch64 and of the x86 int8 replay.  docs/deploy-pi.md, "Check a change on the Pi's
# CPU before copying it", is the user's description.
#
# Steps (each timed; the first failure stops the run, says which step and shows its log tail):
#   - qemu-user-static and debootstrap fetched as Debian packages (apt-get download) and
#     unpacked into the work directory: nothing is installed on the machine, no binfmt_misc
#     handler is registered (the kernel may be shared), the emulator is always called by path;
#   - the arm64 packages of a minimal root with Python: debootstrap only resolves, downloads
#     and verifies them (--download-only: no root-only step, no device node); each .deb is
#     unpacked over a merged /usr with tar --keep-directory-symlink (dpkg-deb -x would
#     replace /lib -> usr/lib and the loader would be lost); a Cortex-A76 /proc/cpuinfo goes
#     into the root (qemu shows the guest the host's, and ONNX Runtime's CPU detection
#     crashes on it);
#   - the project as a wheel, built from the working tree's files (tracked and untracked, not
#     ignored), so entry points and console scripts exist as on a Pi; the device's
#     dependencies (the wheel's own requirements, the hand extra, mne) as aarch64 wheels;
#   - on the host: a demo bundle (re-written with --int8), a synthetic FIF
#     recording, its playback CSV, x86 replays (the FIF also with --int8);
#   - in the emulated Python: every module of edge and firmware_bridge, trr-edge --version,
#     check, replay of the FIF and of the CSV, run on the playback source (the MindRove SDK's
#     aarch64 library streaming its playback board) and on the synthetic source;
#   - the aarch64 replays against the x86 ones; the int8 replays against the float ones on
#     each platform and against each other (the aarch64 difference is printed as an entry of
#     the manifest's int8.platforms, run/aarch64-int8.json);
#   - 'trr-edge measure-int8' of the FIF in the emulated Python (the record of the aarch64
#     difference a user makes on the Pi), the demo run re-written as a bundle with it
#     (trr-export bundle --int8-platform), and 'trr-edge check' in the emulated Python: it
#     must take the model that record decides (int8 within one servo step of the float
#     model there, 0.088 deg, else float; never "no record");
#   - with TRR_AARCH64_LEARN=1 (bookworm's default): the learn extra's aarch64 wheels (torch
#     pinned to TRR_AARCH64_TORCH, a CPU-only aarch64 wheel, and onnx), a tiny keep directory made on
#     the host from the demo bundle (which holds network.npz) and the recording, and one
#     'trr-edge learn --once' round (2 epochs) in the emulated Python: a decision logged.
# Downloads that fail make the run fail ("could not download ...: check the network"): this
# proof lives in CI and is never skipped silently.
#
# Environment:
#   TRR_AARCH64_WORK    work and cache directory (default: .cache/aarch64 in the repository);
#                       the tools, the root and the dependency wheels are kept there and
#                       reused while their recipe is the same; this run's files are in run/
#   TRR_AARCH64_SUITE   bookworm (default; Raspberry Pi OS 12, Python 3.11) or trixie (13, 3.13)
#   TRR_AARCH64_PYTHON  the host's project virtualenv Python (default: .venv/bin/python)
#   TRR_AARCH64_MIRROR  a Debian mirror (default: the one of the machine's own apt sources)
#   TRR_AARCH64_RUN_S   seconds of each emulated 'trr-edge run' (default: 5)
#   TRR_AARCH64_LIMIT_S seconds any one download or emulated command may take (default: 900;
#                       past it the step fails, so a hung mirror never holds CI to its limit)
#   TRR_AARCH64_LEARN   1: also the learner's round (default 1 for bookworm, 0 for trixie)
#   TRR_AARCH64_TORCH   the torch version of the emulated learner (default 2.9.0): PyPI's
#                       aarch64 torch wheels up to 2.9 are CPU-only (about 100 MB); later ones
#                       (2.13.0, the host's here, checked) link CUDA 13 (libtorch_cuda.so needs
#                       libcudart.so.13, cuDNN, NCCL: gigabytes of nvidia wheels) and are refused
set -euo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
HERE=$REPO/tests/platform
WORK=${TRR_AARCH64_WORK:-$REPO/.cache/aarch64}
SUITE=${TRR_AARCH64_SUITE:-bookworm}
HOST_PY=${TRR_AARCH64_PYTHON:-$REPO/.venv/bin/python}
RUN_S=${TRR_AARCH64_RUN_S:-5}
LIMIT_S=${TRR_AARCH64_LIMIT_S:-900}
TOL_DEG=1e-3
# int8 vs float on aarch64, and aarch64 int8 vs x86 int8 (docs/deploy-pi.md, section 11): the
# demo model's int8 differs by about 0.1 deg; saturating x86 kernels made 1.9-7.9 deg
INT8_BOUND_DEG=0.5
PLATFORMS=(--platform manylinux2014_aarch64 --platform manylinux_2_28_aarch64)
# Bump when the way the tools or the root are made changes: cached ones are then rebuilt.
RECIPE=1

die() {
    echo "aarch64: error: $*" >&2
    exit 1
}

case $SUITE in
    bookworm) PYVER=3.11 ;;
    trixie) PYVER=3.13 ;;
    *) die "TRR_AARCH64_SUITE='$SUITE' is not supported: use bookworm (Raspberry Pi OS 12)" \
        "or trixie (13)" ;;
esac
INCLUDE=python3,python$PYVER,libstdc++6,libgomp1
case $SUITE in
    bookworm) LEARN=${TRR_AARCH64_LEARN:-1} ;;
    *) LEARN=${TRR_AARCH64_LEARN:-0} ;;
esac
[[ $LEARN == 0 || $LEARN == 1 ]] || die "TRR_AARCH64_LEARN='$LEARN' must be 0 or 1"
TORCH_VERSION=${TRR_AARCH64_TORCH:-2.9.0}
[[ $TORCH_VERSION =~ ^[0-9]+\.[0-9]+(\.[0-9]+)?$ ]] \
    || die "TRR_AARCH64_TORCH='$TORCH_VERSION' must be a release number, e.g. 2.9.0"
if ! [[ $RUN_S =~ ^[0-9]+$ ]] || ((RUN_S < 2)); then
    die "TRR_AARCH64_RUN_S='$RUN_S' must be a whole number of seconds, at least 2"
fi
if ! [[ $LIMIT_S =~ ^[0-9]+$ ]] || ((LIMIT_S < 60)); then
    die "TRR_AARCH64_LIMIT_S='$LIMIT_S' must be a whole number of seconds, at least 60"
fi
[[ -x $HOST_PY ]] || die "no Python at $HOST_PY: set up the project's virtualenv first" \
    "(README.md, 'set up and pass the tests') or point TRR_AARCH64_PYTHON at one"
HOST_BIN=$(dirname "$HOST_PY")
for tool in "$HOST_BIN/trr-export" "$HOST_BIN/trr-edge"; do
    [[ -x $tool ]] || die "$tool not found: install the project into that virtualenv" \
        "with its export extra (pip install -e '.[export]')"
done
for tool in apt-get dpkg-deb tar wget perl timeout; do
    command -v "$tool" >/dev/null 2>&1 || die "'$tool' not found: this script needs a Debian" \
        "machine (apt-get, dpkg-deb, tar, wget, perl, timeout)"
done

mkdir -p "$WORK"
WORK=$(cd "$WORK" && pwd)  # absolute: the emulated Python is given host paths
TOOLS=$WORK/tools
ROOT=$WORK/root-$SUITE
DEPS=$WORK/site-$SUITE
LEARN_DEPS=$WORK/learn-$SUITE
RUN=$WORK/run
LOGS=$RUN/logs
PROJECT=$RUN/project
QEMU=$TOOLS/usr/bin/qemu-aarch64-static
BUNDLE=$RUN/demo/bundle
BUNDLE_ARM=$RUN/bundle-arm
FIF=$RUN/rec/Subject_01.fif
CSV=$RUN/rec/playback.csv

exec 9>"$WORK/.lock"
if command -v flock >/dev/null 2>&1 && ! flock -n 9; then
    die "another run is using $WORK: wait for it, or set TRR_AARCH64_WORK to another directory"
fi
rm -rf "$RUN"
mkdir -p "$LOGS"

# bounded COMMAND...: COMMAND, stopped after LIMIT_S seconds (exit 124, said in the log)
bounded() {
    local rc=0
    timeout --kill-after=10 "$LIMIT_S" "$@" || rc=$?
    ((rc != 124 && rc != 137)) || echo "stopped after ${LIMIT_S} s (TRR_AARCH64_LIMIT_S): $1 ..."
    return "$rc"
}

now_us() { echo "${EPOCHREALTIME/[.,]/}"; }

seconds_since() {
    local us=$(($(now_us) - $1))
    printf '%d.%d' $((us / 1000000)) $((us / 100000 % 10))
}

T_START=$(now_us)
N=0
NOTE=

# step NAME HINT FUNCTION [ARGS...]: run FUNCTION with errexit in a subshell, its output into
# the step's log; it may write a short note (shown after the step's name) to "$NOTE".
step() {
    local name=$1 hint=$2 t rc log note=
    shift 2
    N=$((N + 1))
    log=$LOGS/$(printf '%02d' "$N")-$1.log
    NOTE=$LOGS/$(printf '%02d' "$N").note
    t=$(now_us)
    set +e
    (
        set -e
        "$@"
    ) >"$log" 2>&1 </dev/null
    rc=$?
    set -e
    [[ -s $NOTE ]] && note=" ($(awk 'NR > 1 { printf ", " } { sub(/ +$/, ""); printf "%s", $0 }' \
        "$NOTE"))"
    if ((rc != 0)); then
        printf '  %2d  %6s s  %s  FAILED\n' "$N" "$(seconds_since "$t")" "$name"
        {
            echo "aarch64: FAILED at step $N, $name (exit $rc)${hint:+: $hint}"
            echo "--- last 40 lines of $log ---"
            tail -n 40 "$log"
            echo "--- all logs of this run: $LOGS"
        } >&2
        exit 1
    fi
    printf '  %2d  %6s s  %s%s\n' "$N" "$(seconds_since "$t")" "$name" "$note"
}

# The emulated Python: the root's interpreter, this run's project wheel, the cached wheels.
guest() {
    bounded env -u PYTHONDONTWRITEBYTECODE -u PYTHONHOME PYTHONNOUSERSITE=1 \
        PYTHONPATH="$PROJECT:$DEPS:$LEARN_DEPS" \
        "$QEMU" -cpu cortex-a76 -L "$ROOT" "$ROOT/usr/bin/python3" "$@"
}

cached() {  # cached STAMP KEY: true when STAMP holds KEY
    [[ -f $1 && $(<"$1") == "$2" ]]
}

wheel_file() {
    local wheels=("$RUN"/wheel/trr_edge-*.whl)
    [[ -f ${wheels[0]} ]] || { echo "no project wheel in $RUN/wheel" >&2; return 1; }
    echo "${wheels[0]}"
}

# A Raspberry Pi 5's /proc/cpuinfo: 4 Cortex-A76 (implementer 0x41, part 0xd0b).
cpuinfo() {
    local i
    for i in 0 1 2 3; do
        printf 'processor\t: %d\nBogoMIPS\t: 108.00\n' "$i"
        printf 'Features\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics fphp asimdhp'
        printf ' cpuid asimdrdm lrcpc dcpop asimddp\n'
        printf 'CPU implementer\t: 0x41\nCPU architecture: 8\nCPU variant\t: 0x4\n'
        printf 'CPU part\t: 0xd0b\nCPU revision\t: 1\n\n'
    done
}

# --- the steps -------------------------------------------------------------------------------

get_tools() {
    local key="tools $RECIPE" debs=$WORK/debs
    if cached "$TOOLS/.trr-tools" "$key" && [[ -x $QEMU ]]; then
        echo "cached" >"$NOTE"
        return
    fi
    rm -rf "$TOOLS" "$TOOLS.tmp" "$debs"
    mkdir -p "$debs" "$TOOLS.tmp"
    cd "$debs"
    if ! bounded apt-get download qemu-user-static debootstrap; then
        # a machine without package lists (a fresh container) needs them once
        ((EUID == 0)) || { echo "apt-get update needs root: run it once, then again"; return 1; }
        bounded apt-get update
        bounded apt-get download qemu-user-static debootstrap
    fi
    for deb in ./*.deb; do
        dpkg-deb -x "$deb" "$TOOLS.tmp"
    done
    # only the aarch64 emulator is used: the package's others stay out of the cache
    find "$TOOLS.tmp/usr/bin" -name 'qemu-*-static' ! -name qemu-aarch64-static -delete
    "$TOOLS.tmp/usr/bin/qemu-aarch64-static" --version | sed -n 1p >"$NOTE"
    echo "$key" >"$TOOLS.tmp/.trr-tools"
    mv "$TOOLS.tmp" "$TOOLS"
    rm -rf "$debs"
}

download_root() {
    local mirror
    if cached "$ROOT/.trr-root" "$SUITE $INCLUDE $RECIPE"; then
        echo "cached" >"$NOTE"
        return
    fi
    mirror=$("$HOST_PY" "$HERE/compare.py" mirror)
    echo "mirror: $mirror"
    echo "$mirror" >"$NOTE"
    rm -rf "$ROOT" "$ROOT.tmp"
    if ! DEBOOTSTRAP_DIR=$TOOLS/usr/share/debootstrap bounded "$TOOLS/usr/sbin/debootstrap" \
        --download-only --arch=arm64 --variant=minbase --include="$INCLUDE" \
        "$SUITE" "$ROOT.tmp" "$mirror"; then
        tail -n 30 "$ROOT.tmp/debootstrap/debootstrap.log" || true
        return 1
    fi
}

unpack_root() {
    local key="$SUITE $INCLUDE $RECIPE" deb n=0
    if cached "$ROOT/.trr-root" "$key"; then
        echo "cached, Debian $(<"$ROOT/etc/debian_version")" >"$NOTE"
        return
    fi
    # merged /usr, as debootstrap's first stage lays it out for arm64
    mkdir -p "$ROOT.tmp/usr/bin" "$ROOT.tmp/usr/sbin" "$ROOT.tmp/usr/lib"
    ln -sfn usr/bin "$ROOT.tmp/bin"
    ln -sfn usr/sbin "$ROOT.tmp/sbin"
    ln -sfn usr/lib "$ROOT.tmp/lib"
    for deb in "$ROOT.tmp"/var/cache/apt/archives/*.deb; do
        dpkg-deb --fsys-tarfile "$deb" | tar -x --keep-directory-symlink -C "$ROOT.tmp"
        n=$((n + 1))
    done
    rm -rf "$ROOT.tmp"/var/cache/apt/archives/*.deb "$ROOT.tmp/debootstrap"
    mkdir -p "$ROOT.tmp/proc"
    cpuinfo >"$ROOT.tmp/proc/cpuinfo"
    [[ -x $ROOT.tmp/usr/bin/python$PYVER && -e $ROOT.tmp/lib/ld-linux-aarch64.so.1 ]] \
        || { echo "the root has no python$PYVER or no aarch64 loader"; return 1; }
    echo "$n packages, Debian $(<"$ROOT.tmp/etc/debian_version")" >"$NOTE"
    echo "$key" >"$ROOT.tmp/.trr-root"
    mv "$ROOT.tmp" "$ROOT"
}

guest_python() {
    guest -c 'import platform; print(platform.machine(), "Python", platform.python_version())' \
        | tee "$NOTE"
    grep -q "^aarch64 Python $PYVER" "$NOTE"
}

build_wheel() {
    local stage=$RUN/source skip=(.) rel
    mkdir -p "$stage" "$RUN/wheel"
    # never the work directory itself, should it be in the tree and not ignored
    if [[ $WORK == "$REPO"/* ]]; then
        rel=${WORK#"$REPO"/}
        skip+=(":(exclude)$rel")
    fi
    # the working tree as it would be committed: tracked and untracked files but no ignored
    # ones, so a stale build/ or egg-info never reaches the wheel (a deleted file is skipped)
    if git -C "$REPO" rev-parse --is-inside-work-tree >/dev/null 2>&1; then
        git -C "$REPO" ls-files -z --cached --others --exclude-standard -- "${skip[@]}" \
            | tar -C "$REPO" --null --ignore-failed-read -T - -c | tar -x -C "$stage"
    else
        tar -C "$REPO" --exclude=./.git --exclude=./.venv --exclude=./.cache --exclude=./build \
            --exclude='*.egg-info' --exclude="./${rel:-.cache}" -c . | tar -x -C "$stage"
    fi
    bounded "$HOST_PY" -m pip wheel -q --no-deps "$stage" -w "$RUN/wheel"
    basename "$(wheel_file)" >"$NOTE"
}

get_deps() {
    local reqs=$RUN/requirements.txt key
    "$HOST_PY" "$HERE/compare.py" requirements "$(wheel_file)" >"$reqs"
    key="$SUITE $PYVER ${PLATFORMS[*]} $(tr '\n' ' ' <"$reqs")"
    if cached "$DEPS/.trr-deps" "$key"; then
        { echo cached; cat "$reqs"; } >"$NOTE"
        return
    fi
    rm -rf "$DEPS" "$DEPS.tmp"
    bounded "$HOST_PY" -m pip install -q --only-binary=:all: "${PLATFORMS[@]}" \
        --python-version "$PYVER" \
        --implementation cp --target "$DEPS.tmp" -r "$reqs"
    cp "$reqs" "$NOTE"
    echo "$key" >"$DEPS.tmp/.trr-deps"
    mv "$DEPS.tmp" "$DEPS"
}

get_learn_deps() {
    local reqs=$RUN/learn-requirements.txt cons=$RUN/learn-constraints.txt key
    "$HOST_PY" "$HERE/compare.py" learn-requirements "$(wheel_file)" --torch "$TORCH_VERSION" \
        >"$reqs"
    # what the device site already has stays as it is (numpy above all)
    find "$DEPS" -maxdepth 1 -name '*.dist-info' -printf '%f\n' \
        | sed -E 's/^(.+)-([^-]+)\.dist-info$/\1==\2/' >"$cons"
    key="$SUITE $PYVER ${PLATFORMS[*]} $(tr '\n' ' ' <"$reqs") $(md5sum <"$cons")"
    if cached "$LEARN_DEPS/.trr-deps" "$key"; then
        { echo cached; cat "$reqs"; } >"$NOTE"
        return
    fi
    rm -rf "$LEARN_DEPS" "$LEARN_DEPS.tmp"
    local pip=("$HOST_PY" -m pip install -q --only-binary=:all: "${PLATFORMS[@]}"
        --python-version "$PYVER" --implementation cp --target "$LEARN_DEPS.tmp" -c "$cons")
    # torch alone first: pip evaluates its requirements' markers on this x86_64 host, so it
    # would ask for the x86_64 CUDA packages; compare.py torch-deps lists the ones aarch64 needs
    bounded "${pip[@]}" --no-deps "$(grep '^torch==' "$reqs")"
    "$HOST_PY" "$HERE/compare.py" torch-deps "$LEARN_DEPS.tmp" >"$RUN/torch-deps.txt"
    grep -v '^torch==' "$reqs" >>"$RUN/torch-deps.txt"
    bounded "${pip[@]}" -r "$RUN/torch-deps.txt"
    if compgen -G "$LEARN_DEPS.tmp/torch/lib/libtorch_cuda*.so" >/dev/null; then
        echo "torch $TORCH_VERSION's aarch64 wheel links CUDA; set TRR_AARCH64_TORCH to a" \
            "CPU-only release (2.9.0)"
        return 1
    fi
    { cat "$reqs"; du -sh "$LEARN_DEPS.tmp" | cut -f1; } >"$NOTE"
    echo "$key" >"$LEARN_DEPS.tmp/.trr-deps"
    mv "$LEARN_DEPS.tmp" "$LEARN_DEPS"
}

install_project() {
    "$HOST_PY" -m pip install -q --no-deps --target "$PROJECT" "$(wheel_file)"
    [[ -f $PROJECT/bin/trr-edge ]] || { echo "the wheel installed no trr-edge script"; return 1; }
}

host_bundle() {
    "$HOST_BIN/trr-export" demo --dir "$RUN/demo" --minutes 1 --epochs 5 --seconds 1
    "$HOST_BIN/trr-export" bundle --run "$RUN/demo/run" --out "$BUNDLE" --int8 --force \
        | tee "$RUN/bundle.out"
    grep '^int8: ' "$RUN/bundle.out" | sed 's/^int8: //; s/, validation MAE.*//' >"$NOTE"
}

host_recording() {
    "$HOST_BIN/trr-export" synth --out "$RUN/rec" --minutes 0.5 --seed 7
    "$HOST_BIN/trr-edge" record-playback --input "$FIF" --out "$CSV"
}

host_replays() {
    "$HOST_BIN/trr-edge" replay --bundle "$BUNDLE" --input "$FIF" --out "$RUN/x86-fif.npz"
    "$HOST_BIN/trr-edge" replay --bundle "$BUNDLE" --input "$CSV" --out "$RUN/x86-csv.npz"
    "$HOST_BIN/trr-edge" replay --bundle "$BUNDLE" --input "$FIF" --int8 \
        --out "$RUN/x86-fif-int8.npz"
}

host_keep() {
    "$HOST_PY" "$HERE/compare.py" keep "$RUN/learn" --bundle "$BUNDLE" --recording "$FIF" \
        --epochs 2 | tee "$NOTE"
}

guest_learn() {
    guest "$PROJECT/bin/trr-edge" learn --config "$RUN/learn/config.yaml" --once 2>&1 \
        | tee "$RUN/learn.log"
    "$HOST_PY" "$HERE/compare.py" decided "$RUN/learn/keep" | tee "$NOTE"
}

guest_imports() {
    guest "$HERE/compare.py" imports | tee "$RUN/imports.txt"
    sed -n 2p "$RUN/imports.txt" | sed 's/, edge from.*//' >"$NOTE"
}

guest_version() {
    guest "$PROJECT/bin/trr-edge" --version | tee "$NOTE"
}

guest_check() {
    guest "$PROJECT/bin/trr-edge" check --bundle "$BUNDLE"
}

guest_replay() {  # guest_replay INPUT OUT [--int8]
    guest "$PROJECT/bin/trr-edge" replay --bundle "$BUNDLE" --input "$1" --out "$2" "${@:3}" \
        | tee "$RUN/replay.out"
    sed 's/ written to .*//' "$RUN/replay.out" >"$NOTE"
}

guest_int8_replay() {
    guest_replay "$FIF" "$RUN/aarch64-fif-int8.npz" --int8
    # where the guest's difference is measured, as the bundle writer records its own
    guest -c 'import json; from edge.model import runtime_platform as p; print(json.dumps(p()))' \
        >"$RUN/aarch64-platform.json"
}

guest_run() {  # guest_run SOURCE NAME
    local out=$RUN/run-$2
    guest "$PROJECT/bin/trr-edge" run --bundle "$BUNDLE" --source "$1" --duration "$RUN_S" \
        --summary-every 2 --telemetry "$out.jsonl" 2>&1 | tee "$out.log"
    {
        "$HOST_PY" "$HERE/compare.py" predictions "$out.jsonl"
        grep -o 'run total: .*| cpu [^|]*' "$out.log" | sed 's/.*| cpu /cpu /' || true
    } | tee "$NOTE"
}

compare_replays() {
    "$HOST_PY" "$HERE/compare.py" angles --tol "$TOL_DEG" --max-file "$RUN/max-diff" \
        "$RUN/x86-fif.npz" "$RUN/aarch64-fif.npz" "$RUN/x86-csv.npz" "$RUN/aarch64-csv.npz"
    echo "max |diff| $(<"$RUN/max-diff") deg, tolerance $TOL_DEG deg" >"$NOTE"
}

compare_int8() {
    "$HOST_PY" "$HERE/compare.py" int8 --bound "$INT8_BOUND_DEG" --bundle "$BUNDLE" \
        --platform "$RUN/aarch64-platform.json" --record "$RUN/aarch64-int8.json" \
        --note "$NOTE" "$RUN/x86-fif.npz" "$RUN/x86-fif-int8.npz" "$RUN/aarch64-fif.npz" \
        "$RUN/aarch64-fif-int8.npz"
}

guest_measure_int8() {
    guest "$PROJECT/bin/trr-edge" measure-int8 --bundle "$BUNDLE" --input "$FIF" \
        --out "$RUN/aarch64-measured.json" --force | tee "$RUN/measure.out"
    sed 's/; record written to .*//' "$RUN/measure.out" >"$NOTE"
}

host_bundle_recorded() {
    # the same run re-written with the record measured there: the device's default model
    "$HOST_BIN/trr-export" bundle --run "$RUN/demo/run" --out "$BUNDLE_ARM" --int8 --force \
        --int8-platform "$RUN/aarch64-measured.json" | tee "$RUN/bundle-arm.out"
    grep 'recorded there' "$RUN/bundle-arm.out" | sed 's/^int8: //' >"$NOTE"
}

guest_int8_default() {
    # the record measured there decides: int8 within one servo step, float beyond it (and
    # never "no record" or "other integer kernels": the guest must find and apply it)
    guest "$PROJECT/bin/trr-edge" check --bundle "$BUNDLE_ARM" | tee "$RUN/check-arm.out"
    local want
    want=$("$HOST_PY" -c 'import json, sys
from edge.model import INT8_EXACT_DEG
r = json.load(open(sys.argv[1]))
print("int8" if r["max_abs_diff_deg"] <= INT8_EXACT_DEG else "float")' \
        "$RUN/aarch64-measured.json")
    if ! grep -q "^model here (aarch64): $want (auto: .* on aarch64 " "$RUN/check-arm.out"; then
        echo "check does not take the model the bundle's aarch64 record decides ($want):"
        grep '^model ' "$RUN/check-arm.out" || true
        return 1
    fi
    grep '^model here' "$RUN/check-arm.out" | sed 's/(auto: |int8 - float| /(/' >"$NOTE"
}

# --- the run ---------------------------------------------------------------------------------

NET="check the network"
MIRROR_FROM="the mirror is the one of the apt sources; TRR_AARCH64_MIRROR overrides it"
echo "aarch64: Debian $SUITE arm64, Python $PYVER, Cortex-A76 under qemu user-mode emulation"
echo "aarch64: work directory $WORK"
step "emulator and debootstrap (apt-get download)" \
    "could not download or unpack qemu-user-static and debootstrap: $NET and the apt sources" \
    get_tools
step "arm64 packages of $SUITE (debootstrap --download-only)" \
    "could not download the $SUITE arm64 packages: $NET ($MIRROR_FROM)" download_root
step "arm64 root (unpacked, Cortex-A76 cpuinfo)" "" unpack_root
step "emulated Python starts" "the emulator cannot run the root's Python" guest_python
step "project wheel (pip wheel --no-deps)" \
    "could not build the project wheel (pip fetches the build backend: $NET)" build_wheel
step "aarch64 wheels of the device dependencies" \
    "could not download the aarch64 wheels: $NET and the package index" get_deps
if ((LEARN)); then
    step "aarch64 wheels of the learn extra (torch, onnx)" \
        "could not download the aarch64 torch or onnx wheels: $NET and the package index" \
        get_learn_deps
fi
step "project wheel into the aarch64 site" "" install_project
step "x86: demo bundle with int8 (trr-export demo, bundle --int8)" "" host_bundle
step "x86: recording and its playback CSV" "" host_recording
step "x86: replay of the FIF and of the CSV, the FIF with --int8" "" host_replays
if ((LEARN)); then
    step "x86: a tiny keep directory and the learner's config" "" host_keep
fi
step "aarch64: import every edge and firmware_bridge module" "" guest_imports
step "aarch64: trr-edge --version" "" guest_version
step "aarch64: trr-edge check" "" guest_check
step "aarch64: trr-edge replay of the FIF" "" guest_replay "$FIF" "$RUN/aarch64-fif.npz"
step "aarch64: trr-edge replay of the playback CSV" "" \
    guest_replay "$CSV" "$RUN/aarch64-csv.npz"
step "aarch64: trr-edge replay --int8 of the FIF" "" guest_int8_replay
step "aarch64: trr-edge run, playback source (MindRove SDK)" "" guest_run "playback:$CSV" playback
step "aarch64: trr-edge run, synthetic source" "" guest_run synthetic synthetic
if ((LEARN)); then
    step "aarch64: trr-edge learn --once (one round, 2 epochs)" \
        "the learner does not run on aarch64" guest_learn
fi
step "aarch64 replays = x86 replays" "the device computes other angles on aarch64" \
    compare_replays
step "aarch64 int8 = float within $INT8_BOUND_DEG deg, = x86 int8" \
    "the int8 model computes other angles on aarch64" compare_int8
step "aarch64: trr-edge measure-int8 of the FIF" "" guest_measure_int8
step "x86: the bundle re-written with the aarch64 int8 record (--int8-platform)" "" \
    host_bundle_recorded
step "aarch64: trr-edge check takes the model the aarch64 record decides" \
    "the device does not apply the bundle's aarch64 int8 record" guest_int8_default
echo "aarch64: OK in $((($(now_us) - T_START) / 1000000)) s (max |diff| $(<"$RUN/max-diff") deg)"
