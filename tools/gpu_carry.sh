#!/usr/bin/env bash
# Keep the quick sweep's finished runs between device machines (see tools/gpu_sweep.sh):
#   bash tools/gpu_carry.sh SNAPSHOT.tgz...   # merge the finished runs of each snapshot (a
#                                             # results.tgz of tools/gpu_daemon.sh) into
#                                             # .gpustate/sweep_runs.tgz; list what it holds
# then pass `carry: [".whl", ".gpustate"]` to the device calls: the sweep stage puts these runs
# back and skips them. Only runs with a sweep_record.json (trained and every mode evaluated)
# are kept; a later snapshot's copy of a run replaces an earlier one.
set -eu
ST=.gpustate/sweep_runs.tgz
acc=$(mktemp -d); mkdir -p "$acc/sweep_runs/runs" .gpustate
[ -f "$ST" ] && tar xzf "$ST" -C "$acc"
for snap in "$@"; do
  tmp=$(mktemp -d); tar xzf "$snap" -C "$tmp"
  for rec in $(find "$tmp" -name sweep_record.json -path '*/runs/*'); do
    r=$(dirname "$rec"); n=$(basename "$r")
    rm -rf "$acc/sweep_runs/runs/$n"; cp -r "$r" "$acc/sweep_runs/runs/$n"
  done
  rm -rf "$tmp"
done
tar czf "$ST.tmp" -C "$acc" sweep_runs && mv -f "$ST.tmp" "$ST"
echo "$ST: $(ls "$acc/sweep_runs/runs" | tr '\n' ' ')"
rm -rf "$acc"
