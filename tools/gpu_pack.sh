# Sourced by tools/gpu_session.sh and tools/gpu_daemon.sh: `pack_results DIR TGZ` packs what the
# stages wrote under DIR into TGZ (logs, JSON, reports, plots), leaving out what is large or
# unneeded here: checkpoints, arrays, profiler dumps, videos, and any file over 2 MB (the device
# tool brings back at most 16 MiB a file). Written to a temporary file, then renamed, so a reader
# never sees half an archive.
pack_results() {
  local dir=$1 dest=$2
  (cd "$dir" && find . -type f -size -2M -not -path '*/checkpoints/*' -not -name 'results.tgz*' \
     -not -name '*.npy' -not -name '*.npz' -not -name '*.msgpack' -not -name '*.xplane.pb' \
     -not -name 'perfetto_trace.json.gz' -not -name '*.gif' -not -name '*.mp4' -print0 \
   | tar czf "$dest.tmp" --null -T - 2>/dev/null)
  mv -f "$dest.tmp" "$dest"
}
