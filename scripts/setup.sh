#!/usr/bin/env bash
# Create .venv and install SkillMemo with every extra from the project's own files.
#   bash scripts/setup.sh                # everything: torch 2.13.0 CPU, pybullet, airo-models, rerun-sdk, dev tools
#   EXTRAS=dev bash scripts/setup.sh     # core + tests only (no torch, no pybullet)
#   EXTRAS=core bash scripts/setup.sh    # the memory service alone (what the memd image runs)
#   EXTRAS=robot,dev bash scripts/setup.sh  # a real UR5e: ur-rtde and torch (docs/robot_guide.md)
#   VERBOSE=1 bash scripts/setup.sh      # pip's own output too
# Prints one line per step ("[k/4] ...") with its time, and a heartbeat during the long install.
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS="${EXTRAS:-all,dev}"
PY="${PYTHON:-python3}"
PIP_QUIET=(--quiet --progress-bar off)
[ "${VERBOSE:-0}" = 1 ] && PIP_QUIET=()
T0=$SECONDS

step() {  # step K "what" : prints the line, and the time since the start
    printf '[%s/4] %s (%ds so far)\n' "$1" "$2" "$((SECONDS - T0))"
}

# run a long command, printing a line every 30 s so a quiet pip does not look hung
with_heartbeat() {
    "$@" &
    local pid=$! ticks=0
    while kill -0 "$pid" 2>/dev/null; do
        sleep 5
        ticks=$((ticks + 1))
        if [ $((ticks % 6)) -eq 0 ] && kill -0 "$pid" 2>/dev/null; then
            printf '      ... still installing, %ds in this step\n' "$((ticks * 5))"
        fi
    done
    wait "$pid"
}

if [ -x .venv/bin/python ]; then
    step 1 "using the existing .venv ($(.venv/bin/python -V 2>&1))"
else
    step 1 "creating .venv with $("$PY" -V 2>&1)"
    "$PY" -m venv .venv
fi
step 2 "upgrading pip"
.venv/bin/python -m pip install "${PIP_QUIET[@]}" --upgrade pip
case "$EXTRAS" in
    core) SPEC="."; WHAT="the core (eclipse-zenoh, numpy, msgspec, mcap; about 1 min)" ;;
    dev) SPEC=".[dev]"; WHAT="the core and the test tools (no torch, no pybullet; 1-2 min)" ;;
    *) SPEC=".[${EXTRAS}]"
       # torch==2.13.0 (the policy extra; robot and all include it) is the CPU build that lies on this machine's disk.
       case ",$EXTRAS," in
           *,all,*) WHAT="skillmemo[${EXTRAS}]: torch 2.13.0 CPU, pybullet, airo-models, rerun-sdk, matplotlib, ur-rtde, pyarrow (the longest step: about 5 min on 2 shared cores)" ;;
           *) WHAT="skillmemo[${EXTRAS}] (torch 2.13.0 CPU with policy or robot, pybullet with sim, ur-rtde with robot)" ;;
       esac ;;
esac
step 3 "installing $WHAT"
# the policy extra accepts torch 2.11-2.14: pin the CPU build that lies on disk first, so pip never picks a CUDA one
case ",$EXTRAS," in *,all,*|*,policy,*|*,robot,*) with_heartbeat .venv/bin/python -m pip install "${PIP_QUIET[@]}" torch==2.13.0 ;; esac
with_heartbeat .venv/bin/python -m pip install "${PIP_QUIET[@]}" -e "$SPEC"
step 4 "checking the install"
.venv/bin/python -c "import skillmemo.protocol, skillmemo.client, skillmemo.memory_server; print('      skillmemo installed with extras: ${EXTRAS}')"
printf 'done in %dm%02ds\n' "$(((SECONDS - T0) / 60))" "$(((SECONDS - T0) % 60))"
