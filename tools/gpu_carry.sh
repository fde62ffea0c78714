#!/usr/bin/env bash
# Keep a sweep's finished work between device machines (tools/gpu_carry.py does the merging):
#   bash tools/gpu_carry.sh SNAPSHOT.tgz...                 # the quick sweep's .gpustate/sweep_runs.tgz
#   CARRY_STATE=.gpustate/study.tgz bash tools/gpu_carry.sh SNAPSHOT.tgz...   # the study's
# merges the trained runs and their evaluations (finished, or as far as their journals got) of
# each snapshot (a results.tgz of tools/gpu_daemon.sh) into the state file and lists what it
# holds. Then pass `carry: [".whl", ".gpustate"]` to the device calls: the sweep and study stages
# put these runs back and skip what is finished.
set -eu
exec python3 "$(dirname "$0")/gpu_carry.py" "${CARRY_STATE:-.gpustate/sweep_runs.tgz}" "$@"
