# Sourced by tools/gpu_session.sh and tools/gpu_daemon.sh: `pack_results DIR TGZ` packs what the
# stages wrote under DIR into TGZ (logs, JSON, reports, plots), leaving out what is large or
# unneeded here: checkpoints, arrays, profiler dumps, videos. Written to a temporary file, then
# renamed, so a reader never sees half an archive.
pack_results() {
  local dir=$1 dest=$2
  tar czf "$dest.tmp" -C "$dir" --exclude results.tgz --exclude results.tgz.tmp --exclude checkpoints \
    --exclude '*.npy' --exclude '*.msgpack' --exclude '*.xplane.pb' --exclude 'perfetto_trace.json.gz' \
    --exclude '*.gif' --exclude '*.mp4' . 2>/dev/null
  mv -f "$dest.tmp" "$dest"
}
