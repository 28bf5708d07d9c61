#!/usr/bin/env bash
# Create .venv and install SkillMemo with every extra from the project's own files.
#   EXTRAS=dev bash scripts/setup.sh     # core + tests only (no torch, no pybullet)
#   EXTRAS=core bash scripts/setup.sh    # the memory service alone (what the memd image runs)
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS="${EXTRAS:-all,dev}"
PY="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
# torch==2.13.0 (the policy extra) is the CPU build that lies on this machine's disk.
if [ "$EXTRAS" = core ]; then SPEC="."; else SPEC=".[${EXTRAS}]"; fi
# the policy extra accepts torch 2.11-2.14: pin the CPU build first, so pip never picks a CUDA one
case ",$EXTRAS," in *,all,*|*,policy,*) .venv/bin/python -m pip install --quiet torch==2.13.0 ;; esac
.venv/bin/python -m pip install --quiet -e "$SPEC"
.venv/bin/python -c "import skillmemo.protocol, skillmemo.memory_server; print('skillmemo installed with extras: ${EXTRAS}')"
