#!/usr/bin/env bash
# Install, update or remove the trr-edge service on a Raspberry Pi (or any systemd machine).
#
#   sudo systemd/install.sh                  install or update, enable, start if a bundle exists
#   sudo systemd/install.sh --realtime       also install the real-time scheduling drop-in
#   sudo systemd/install.sh --learn          also install the learner (trr-edge-learn.service,
#                                            the learn extra: torch)
#   sudo systemd/install.sh --uninstall      remove the service, keep config and bundles
#   sudo systemd/install.sh --purge          remove everything, config and bundles included
#   DESTDIR=/tmp/stage systemd/install.sh --no-venv
#                                            lay the files out under a staging root; no
#                                            system changes (user, systemctl, udevadm)
#
# Running it again with the same options changes nothing; an existing
# /etc/trr-edge/config.yaml is never overwritten. See docs/deploy-pi.md.

set -euo pipefail

readonly SERVICE=trr-edge
readonly UNIT_NAME=trr-edge.service
readonly LEARN_UNIT_NAME=trr-edge-learn.service
readonly DEFAULT_PREFIX=/opt/trr-edge

PROG=$(basename "$0")

log() { printf '%s: %s\n' "$PROG" "$*"; }
warn() { printf '%s: warning: %s\n' "$PROG" "$*" >&2; }
die() {
    printf '%s: error: %s\n' "$PROG" "$*" >&2
    exit 1
}

usage() {
    cat <<EOF
Usage: [DESTDIR=DIR] $PROG [options]

Installs the trr-edge daemon as a systemd service: a system user, a Python virtual
environment with the package, the unit, the udev rule for the hand's USB serial adapter,
/etc/trr-edge/config.yaml (only if absent) and /var/lib/trr-edge/bundles.

Options:
  --prefix DIR      where the virtual environment goes (default $DEFAULT_PREFIX)
  --source DIR      the trr-edge source tree to install from (default: this script's
                    parent directory)
  --python PYTHON   the interpreter that creates the virtual environment (default python3)
  --no-venv         do not create the virtual environment or pip install the package
  --realtime        also install the real-time scheduling drop-in
  --learn           also install the learner beside the daemon (trr-edge-learn.service and
                    the learn extra, torch, in the venv); it deploys into bundles/, so that
                    directory becomes the service user's
  --no-enable       do not enable the service at boot
  --no-start        do not start or restart the service
  --uninstall       remove the unit, udev rule, virtual environment and user; keep
                    /etc/trr-edge and /var/lib/trr-edge
  --purge           like --uninstall, and also delete /etc/trr-edge and /var/lib/trr-edge
  -h, --help        show this help

Environment:
  DESTDIR           install under this root instead of /, for tests and packaging: no user
                    is created and systemctl/udevadm are not run (the commands that would
                    run are printed). A virtual environment made under DESTDIR records
                    DESTDIR in its paths; package with --no-venv.
EOF
}

# --- options -----------------------------------------------------------------------------------

PREFIX=$DEFAULT_PREFIX
SOURCE=
PYTHON=python3
WITH_VENV=1
REALTIME=0
LEARN=0
ENABLE=1
START=1
UNINSTALL=0
PURGE=0

need_value() {
    [[ $# -ge 2 && -n $2 ]] || die "option $1 needs a value (see --help)"
}

while [[ $# -gt 0 ]]; do
    case $1 in
        --prefix) need_value "$@"; PREFIX=$2; shift 2 ;;
        --prefix=*) PREFIX=${1#*=}; shift ;;
        --source) need_value "$@"; SOURCE=$2; shift 2 ;;
        --source=*) SOURCE=${1#*=}; shift ;;
        --python) need_value "$@"; PYTHON=$2; shift 2 ;;
        --python=*) PYTHON=${1#*=}; shift ;;
        --no-venv) WITH_VENV=0; shift ;;
        --realtime) REALTIME=1; shift ;;
        --learn) LEARN=1; shift ;;
        --no-enable) ENABLE=0; shift ;;
        --no-start) START=0; shift ;;
        --uninstall) UNINSTALL=1; shift ;;
        --purge) UNINSTALL=1; PURGE=1; shift ;;
        -h | --help) usage; exit 0 ;;
        *) die "unknown option '$1' (see --help)" ;;
    esac
done

# The prefix ends up in the unit's ExecStart= and in a sed expression: keep it to a plain
# absolute path.
[[ $PREFIX =~ ^/[A-Za-z0-9._/-]*[A-Za-z0-9._-]$ ]] \
    || die "--prefix must be an absolute path of letters, digits and . _ - / (got '$PREFIX')"
[[ $PREFIX != / && ! $PREFIX =~ (^|/)\.\.?(/|$) ]] \
    || die "--prefix must not be / nor contain . or .. components (got '$PREFIX')"

DESTDIR=${DESTDIR:-}
if [[ -n $DESTDIR ]]; then
    [[ $DESTDIR == /* ]] || die "DESTDIR must be an absolute path (got '$DESTDIR')"
    DESTDIR=${DESTDIR%/}
    [[ -n $DESTDIR ]] || die "DESTDIR=/ is the real root: unset DESTDIR instead"
    STAGING=1
else
    STAGING=0
    [[ $EUID -eq 0 ]] || die "must run as root (sudo $0 ...), or set DESTDIR to install into a staging root"
fi

if [[ -z $SOURCE ]]; then
    SOURCE=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
fi

# --- paths -------------------------------------------------------------------------------------

ETC_UNIT=$DESTDIR/etc/systemd/system/$UNIT_NAME
ETC_DROPIN_DIR=$DESTDIR/etc/systemd/system/$UNIT_NAME.d
ETC_DROPIN=$ETC_DROPIN_DIR/realtime.conf
ETC_LEARN_UNIT=$DESTDIR/etc/systemd/system/$LEARN_UNIT_NAME
ETC_RULE=$DESTDIR/etc/udev/rules.d/99-trr-edge.rules
CONFIG_DIR=$DESTDIR/etc/trr-edge
CONFIG=$CONFIG_DIR/config.yaml
STATE_DIR=$DESTDIR/var/lib/trr-edge
BUNDLES_DIR=$STATE_DIR/bundles
PREFIX_DIR=$DESTDIR$PREFIX
VENV=$PREFIX_DIR/venv
DOC_DIR=$PREFIX_DIR/share/doc/trr-edge

# --- helpers -----------------------------------------------------------------------------------

# The command line as one could paste it into a shell.
quoted() {
    local arg out=()
    for arg in "$@"; do
        if [[ $arg =~ ^[A-Za-z0-9_./:=@,+-]+$ ]]; then
            out+=("$arg")
        else
            out+=("$(printf '%q' "$arg")")
        fi
    done
    printf '%s' "${out[*]}"
}

# Run a command that changes the live system; under DESTDIR only say what would run.
sys() {
    if [[ $STAGING -eq 1 ]]; then
        log "would run: $(quoted "$@")"
    else
        log "running: $(quoted "$@")"
        "$@"
    fi
}

CHANGED=0

# Temporary files and directories, removed however the script ends.
RENDERED=
STAGE=
cleanup() {
    if [[ -n $RENDERED ]]; then rm -f -- "$RENDERED"; fi
    if [[ -n $STAGE ]]; then rm -rf -- "$STAGE"; fi
}
trap cleanup EXIT

# install_file SRC DEST MODE: copy unless DEST already has the same content and mode.
install_file() {
    local src=$1 dest=$2 mode=$3
    if [[ -f $dest ]] && cmp -s "$src" "$dest" && [[ $(stat -c %a "$dest") == "${mode#0}" ]]; then
        log "unchanged: $dest"
        return 0
    fi
    install -D -m "$mode" "$src" "$dest"
    log "installed: $dest"
    CHANGED=1
}

remove_file() {
    if [[ -e $1 || -L $1 ]]; then
        rm -f -- "$1"
        log "removed: $1"
    fi
}

remove_empty_dirs() {
    local dir
    for dir in "$@"; do
        if [[ -d $dir ]] && rmdir -- "$dir" 2>/dev/null; then
            log "removed: $dir"
        fi
    done
}

user_exists() { getent passwd "$SERVICE" >/dev/null; }

# --- uninstall ---------------------------------------------------------------------------------

uninstall() {
    if [[ $STAGING -eq 1 ]] || systemctl cat "$UNIT_NAME" >/dev/null 2>&1; then
        # A unit that is already gone makes disable fail; that is the goal reached.
        sys systemctl disable --now "$UNIT_NAME" || warn "could not disable $UNIT_NAME"
    fi
    if [[ -f $ETC_LEARN_UNIT ]]; then
        sys systemctl disable --now "$LEARN_UNIT_NAME" || warn "could not disable $LEARN_UNIT_NAME"
    fi
    remove_file "$ETC_LEARN_UNIT"
    remove_file "$ETC_UNIT"
    remove_file "$ETC_DROPIN"
    remove_empty_dirs "$ETC_DROPIN_DIR"
    remove_file "$ETC_RULE"
    remove_file "$DOC_DIR/deploy-pi.md"
    if [[ -d $VENV ]]; then
        # Only delete what is recognisably a virtual environment.
        [[ -f $VENV/pyvenv.cfg ]] || die "$VENV is not a virtual environment (no pyvenv.cfg); not deleting it"
        rm -rf -- "$VENV"
        log "removed: $VENV"
    fi
    remove_empty_dirs "$DOC_DIR" "$PREFIX_DIR/share/doc" "$PREFIX_DIR/share" "$PREFIX_DIR"

    sys systemctl daemon-reload
    sys udevadm control --reload

    if [[ $STAGING -eq 1 ]]; then
        sys userdel "$SERVICE"
    elif user_exists; then
        sys userdel "$SERVICE"
    fi

    if [[ $PURGE -eq 1 ]]; then
        local dir
        for dir in "$CONFIG_DIR" "$STATE_DIR"; do
            if [[ -e $dir ]]; then
                rm -rf -- "$dir"
                log "purged: $dir"
            fi
        done
    else
        if [[ -e $CONFIG_DIR ]]; then
            log "kept: $CONFIG_DIR (delete it, or use --purge)"
        fi
        if [[ -e $STATE_DIR ]]; then
            log "kept: $STATE_DIR with its bundles (delete it, or use --purge)"
        fi
    fi
    log "trr-edge removed"
}

# --- install -----------------------------------------------------------------------------------

check_source() {
    [[ -d $SOURCE ]] || die "source directory '$SOURCE' does not exist (use --source DIR)"
    SOURCE=$(cd "$SOURCE" && pwd)
    local f
    for f in systemd/trr-edge.service systemd/99-trr-edge.rules systemd/trr-edge-realtime.conf; do
        [[ -f $SOURCE/$f ]] || die "'$SOURCE' is not a trr-edge source tree: $f is missing"
    done
    if [[ $WITH_VENV -eq 1 && ! -f $SOURCE/pyproject.toml ]]; then
        die "'$SOURCE' has no pyproject.toml, so the package cannot be installed (or use --no-venv)"
    fi
}

create_user() {
    local groups=() group
    for group in dialout video; do
        if getent group "$group" >/dev/null || [[ $STAGING -eq 1 ]]; then
            groups+=("$group")
        else
            warn "group '$group' does not exist on this machine; not adding $SERVICE to it"
        fi
    done
    local joined
    joined=$(IFS=,; echo "${groups[*]}")
    if [[ $STAGING -eq 0 ]] && user_exists; then
        log "unchanged: user $SERVICE exists"
    else
        # A group left behind by an earlier removal would make --user-group fail.
        local group_option=--user-group
        if [[ $STAGING -eq 0 ]] && getent group "$SERVICE" >/dev/null; then
            group_option=--gid=$SERVICE
        fi
        sys useradd --system "$group_option" --home-dir /var/lib/trr-edge --no-create-home \
            --shell /usr/sbin/nologin --comment "TRR Edge daemon" "$SERVICE"
    fi
    # usermod --append only adds: running it again is harmless.
    if [[ -n $joined ]]; then
        sys usermod --append --groups "$joined" "$SERVICE"
    fi
}

create_venv() {
    if [[ $WITH_VENV -eq 0 ]]; then
        log "skipping the virtual environment (--no-venv)"
        if [[ ! -x $VENV/bin/trr-edge ]]; then
            warn "$VENV/bin/trr-edge does not exist: the unit's ExecStart= needs it"
        fi
        return 0
    fi
    command -v "$PYTHON" >/dev/null || die "python interpreter '$PYTHON' not found (use --python, or: apt install python3)"
    "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 10))' \
        || die "$PYTHON is older than Python 3.10, which trr-edge needs"
    if [[ ! -x $VENV/bin/python ]]; then
        "$PYTHON" -c 'import ensurepip, venv' 2>/dev/null \
            || die "$PYTHON cannot create virtual environments: apt install python3-venv"
        log "creating virtual environment $VENV"
        "$PYTHON" -m venv "$VENV"
    else
        log "unchanged: virtual environment $VENV exists"
    fi
    # pip builds in the directory it is given and leaves build/ and *.egg-info behind; as
    # root that would put root-owned files into the user's clone. Build from a copy.
    STAGE=$(mktemp -d)
    tar -C "$SOURCE" --exclude=./.git --exclude=./build --exclude='./*.egg-info' \
        --exclude=./.venv -cf - . | tar -C "$STAGE" -xf -
    local extras=hand
    if [[ $LEARN -eq 1 ]]; then extras=hand,learn; fi
    log "installing trr-edge[$extras] from $SOURCE into $VENV (this takes a while the first time)"
    "$VENV/bin/python" -m pip install --disable-pip-version-check --quiet "${STAGE}[$extras]"
    # New code only runs after a restart.
    CHANGED=1
}

install_files() {
    # The unit as shipped names the default prefix; write the chosen one into it.
    RENDERED=$(mktemp)
    sed "s#$DEFAULT_PREFIX#$PREFIX#g" "$SOURCE/systemd/trr-edge.service" >"$RENDERED"
    install_file "$RENDERED" "$ETC_UNIT" 0644

    if [[ $REALTIME -eq 1 ]]; then
        install_file "$SOURCE/systemd/trr-edge-realtime.conf" "$ETC_DROPIN" 0644
    elif [[ -f $ETC_DROPIN ]]; then
        log "left in place: $ETC_DROPIN (real-time scheduling stays on; delete it and run 'systemctl daemon-reload' to turn it off)"
    fi

    if [[ $LEARN -eq 1 ]]; then
        [[ -f $SOURCE/systemd/$LEARN_UNIT_NAME ]] \
            || die "'$SOURCE' has no systemd/$LEARN_UNIT_NAME, which --learn installs"
        sed "s#$DEFAULT_PREFIX#$PREFIX#g" "$SOURCE/systemd/$LEARN_UNIT_NAME" >"$RENDERED"
        install_file "$RENDERED" "$ETC_LEARN_UNIT" 0644
    elif [[ -f $ETC_LEARN_UNIT ]]; then
        log "left in place: $ETC_LEARN_UNIT (the learner stays installed; --uninstall removes it)"
    fi

    install_file "$SOURCE/systemd/99-trr-edge.rules" "$ETC_RULE" 0644

    if [[ -f $SOURCE/docs/deploy-pi.md ]]; then
        install_file "$SOURCE/docs/deploy-pi.md" "$DOC_DIR/deploy-pi.md" 0644
    fi

    install -d -m 0755 "$CONFIG_DIR"
    if [[ -e $CONFIG ]]; then
        log "kept: $CONFIG (an existing config is never overwritten)"
    elif [[ -f $SOURCE/systemd/config.example.yaml ]]; then
        install -m 0644 "$SOURCE/systemd/config.example.yaml" "$CONFIG"
        log "installed: $CONFIG (from systemd/config.example.yaml; edit it for your hand and armband)"
    else
        warn "$SOURCE/systemd/config.example.yaml not found: $CONFIG was not created; write it before starting the service"
    fi

    # /var/lib/trr-edge matches the unit's StateDirectory= (owner trr-edge, mode 0750);
    # bundles/ stays root's: bundles are put there by the administrator, the daemon only
    # reads them.
    install -d -m 0750 "$STATE_DIR"
    install -d -m 0755 "$BUNDLES_DIR"
    sys chown "$SERVICE:$SERVICE" "$STATE_DIR"
    if [[ $LEARN -eq 1 ]]; then
        # the learner (the service user) deploys its candidates there
        sys chown "$SERVICE:$SERVICE" "$BUNDLES_DIR"
    fi
}

install_all() {
    check_source
    log "installing from $SOURCE into ${DESTDIR:-/} (prefix $PREFIX)"
    create_user
    create_venv
    install_files

    sys systemctl daemon-reload
    sys udevadm control --reload
    # Apply the rule (the FTDI latency timer) to an adapter that is already plugged in.
    sys udevadm trigger --action=change --subsystem-match=usb-serial

    if [[ $ENABLE -eq 1 ]]; then
        sys systemctl enable "$UNIT_NAME"
        if [[ $LEARN -eq 1 ]]; then sys systemctl enable "$LEARN_UNIT_NAME"; fi
    else
        log "not enabling $UNIT_NAME (--no-enable)"
    fi

    if [[ $START -eq 0 ]]; then
        log "not starting $UNIT_NAME (--no-start)"
    elif [[ ! -e $CONFIG ]]; then
        warn "not starting $UNIT_NAME: $CONFIG does not exist yet"
    elif [[ ! -e $STATE_DIR/current ]]; then
        log "not starting $UNIT_NAME: no bundle yet. Copy one into $BUNDLES_DIR/NAME, point"
        log "  $STATE_DIR/current at it, check it with 'trr-edge check', then run"
        log "  'systemctl start $UNIT_NAME' (docs/deploy-pi.md)"
    elif [[ $CHANGED -eq 1 ]]; then
        sys systemctl restart "$UNIT_NAME"
        if [[ $LEARN -eq 1 ]]; then sys systemctl restart "$LEARN_UNIT_NAME"; fi
    else
        sys systemctl start "$UNIT_NAME"
        if [[ $LEARN -eq 1 ]]; then sys systemctl start "$LEARN_UNIT_NAME"; fi
    fi
    log "done"
}

if [[ $UNINSTALL -eq 1 ]]; then
    uninstall
else
    install_all
fi
