#!/usr/bin/env bash
# Run the whole holocart test suite on this machine (a fresh one included):
#
#     bash tests/run.sh [PYTEST_ARGS...]      e.g. -x, -k name, -v
#
#  1. pip install -e '.[test]'
#  2. pytest -m "not vcan" on the host, on every CPU: pytest-xdist's
#     `-n logical --dist worksteal` (one worker process per CPU; the tests
#     marked slow start first, see tests/conftest.py)
#  3. pytest -m vcan with HOLOCART_REQUIRE_VCAN=1 (a missing vcan0 fails
#     instead of skipping): directly if a native vcan0 is up, else inside
#     User-Mode Linux through .ci/uml-vcan (installing user-mode-linux, kmod
#     and can-utils with apt-get when missing and running as root); in one
#     process (-n 0): its tests share vcan0 and read back all of its traffic.
# PYTEST_ARGS go to both pytest runs (don't pass -m: the split uses it);
# -n 0 runs the host part in one process too (as --pdb does by itself).
# Exit status: 0 only if both parts pass ("no tests collected", pytest's
# exit 5, counts as a pass); otherwise the failing part's pytest status.
#
# Environment: PYTHON (default python3); HOLOCART_VCAN_MODE=auto|native|uml
# (default auto); UML_VCAN_TIMEOUT etc. (see .ci/uml-vcan).
set -uo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.." || exit 2
PYTHON=${PYTHON:-python3}
mode=${HOLOCART_VCAN_MODE:-auto}

say() { printf '\n=== tests/run.sh: %s\n' "$*"; }
die() { printf 'tests/run.sh: error: %s\n' "$*" >&2; exit 2; }

work=$(mktemp -d "${TMPDIR:-/tmp}/holocart-run.XXXXXX") || die "mktemp failed"
trap 'rm -rf "$work"' EXIT

for a in "$@"; do
    case $a in
        -m|-m*|--markexpr*) die "don't pass -m: tests/run.sh selects 'not vcan' / 'vcan' itself" ;;
    esac
done

# ------------------------------------------------------------ 1. install
say "pip install -e '.[test]'"
export PIP_ROOT_USER_ACTION=ignore PIP_DISABLE_PIP_VERSION_CHECK=1
if ! "$PYTHON" -m pip install -q -e '.[test]' >"$work/pip.log" 2>&1; then
    cat "$work/pip.log" >&2
    die "pip install -e '.[test]' failed"
fi
grep -v -E '^\s*$|Running pip as the .root. user|^\[notice\]' "$work/pip.log" || true
py=$("$PYTHON" -c 'import sys; print(sys.executable)') || die "$PYTHON does not run"

# --------------------------------------------------- 2. vcan prerequisites
native_vcan() {
    command -v ip >/dev/null 2>&1 && ip link show vcan0 2>/dev/null | grep -q '[<,]UP[,>]'
}
case $mode in
    auto) if native_vcan; then mode=native; else mode=uml; fi ;;
    native) native_vcan || die "HOLOCART_VCAN_MODE=native but no vcan0 is up (ip link add dev vcan0 type vcan; ip link set up vcan0)" ;;
    uml) ;;
    *) die "HOLOCART_VCAN_MODE must be auto, native or uml (not '$mode')" ;;
esac

need=()
command -v candump >/dev/null 2>&1 && command -v cansend >/dev/null 2>&1 || need+=(can-utils)
if [ "$mode" = uml ]; then
    { command -v linux.uml || [ -x /usr/bin/linux.uml ]; } >/dev/null 2>&1 || need+=(user-mode-linux)
    { command -v insmod || [ -x /usr/sbin/insmod ] || [ -x /sbin/insmod ]; } >/dev/null 2>&1 || need+=(kmod)
    command -v ip >/dev/null 2>&1 || need+=(iproute2)
    # .ci/uml-vcan compiles a small ptrace shim that UML needs on AVX-512/AMX CPUs
    { command -v cc || command -v gcc; } >/dev/null 2>&1 || need+=(gcc libc6-dev)
fi
if [ ${#need[@]} -gt 0 ]; then
    if [ "$mode" = uml ]; then
        # user-mode-linux, kmod and can-utils are what the UML run needs
        for p in user-mode-linux kmod can-utils; do
            [[ " ${need[*]} " == *" $p "* ]] || need+=("$p")
        done
    fi
    if [ "$(id -u)" != 0 ]; then
        die "vcan tests need: ${need[*]}.  Install them as root: apt-get update && apt-get install -y ${need[*]}"
    fi
    say "apt-get install -y ${need[*]}"
    export DEBIAN_FRONTEND=noninteractive
    if ! { apt-get update -q && apt-get install -y -q "${need[@]}"; } >"$work/apt.log" 2>&1; then
        tail -n 40 "$work/apt.log" >&2
        die "apt-get install ${need[*]} failed"
    fi
fi

# ------------------------------------------------------------- pytest runs
# run_part NAME CMD...: stream output, remember its closing line and status
declare -A part_rc part_line part_secs
run_part() {
    local name=$1; shift
    local t0=$SECONDS
    "$@" 2>&1 | tee "$work/$name.log"
    local rc=${PIPESTATUS[0]}
    part_secs[$name]=$((SECONDS - t0))
    part_line[$name]=$(sed -e 's/\x1b\[[0-9;]*m//g' "$work/$name.log" |
        grep -E '^(=+ )?(no tests ran|[0-9]+ [a-z]+).* in [0-9.]+s( \([0-9:]+\))?( =+)?$' |
        tail -n 1)
    if [ "$rc" = 5 ]; then
        echo "(pytest exit 5, no tests collected: counted as a pass)"
        rc=0
    fi
    part_rc[$name]=$rc
}

args=; [ $# -gt 0 ] && args=$(printf ' %q' "$@")
# the host part in parallel (PYTEST_ARGS after: a -n of theirs wins); the
# vcan part serial whatever PYTEST_ARGS say (-n 0 last)
say "host tests: pytest -m 'not vcan' -n logical --dist worksteal$args"
run_part host "$py" -m pytest -m "not vcan" -n logical --dist worksteal "$@"

if [ "$mode" = native ]; then
    say "vcan tests on native vcan0: pytest -m vcan$args -n 0"
    HOLOCART_REQUIRE_VCAN=1 run_part vcan "$py" -m pytest -m vcan "$@" -n 0
else
    say "vcan tests in User-Mode Linux (.ci/uml-vcan): pytest -m vcan$args -n 0"
    # Like `pyenv exec`: the interpreter's own bin dir first (inside UML every
    # process start is costly, and pyenv's shims start a dozen).
    HOLOCART_REQUIRE_VCAN=1 PATH="$(dirname "$py"):$PATH" \
        run_part vcan .ci/uml-vcan "$py" -m pytest -m vcan "$@" -n 0
fi

# --------------------------------------------------------------- summary
total() {  # total WORD: sum of "N WORD" over both closing lines
    local n=0 k
    for k in host vcan; do
        local v
        v=$(grep -oE "[0-9]+ $1" <<<"${part_line[$k]:-}" | grep -oE '^[0-9]+' || true)
        n=$((n + ${v:-0}))
    done
    echo "$n"
}
say "summary"
strip() { sed -e 's/^=* *//; s/ *=*$//' <<<"${1:-(no pytest closing line)}"; }
printf 'host part (-m "not vcan", on the host): %s  [exit %s, %ss]\n' \
    "$(strip "${part_line[host]:-}")" "${part_rc[host]}" "${part_secs[host]}"
printf 'vcan part (-m vcan, %s vcan0): %s  [exit %s, %ss]\n' \
    "$( [ "$mode" = uml ] && echo "User-Mode Linux" || echo native)" \
    "$(strip "${part_line[vcan]:-}")" "${part_rc[vcan]}" "${part_secs[vcan]}"
failed=$(( $(total failed) + $(total error) ))   # "N error" and "N errors"
echo "total: $(total passed) passed, $failed failed, $(total skipped) skipped"

if [ "${part_rc[host]}" != 0 ]; then exit "${part_rc[host]}"; fi
if [ "${part_rc[vcan]}" != 0 ]; then exit "${part_rc[vcan]}"; fi
exit 0
