#!/bin/sh
# ExecStartPre of gatelight.service: refuses to start the stack when /dev/shm has less
# free space than GATELIGHT_SHM_MIN_MB (iceoryx2 allocates every pool at start).
set -eu
need="${GATELIGHT_SHM_MIN_MB:-256}"
shm="${GATELIGHT_SHM_DIR:-/dev/shm}"
free=$(df -Pm "$shm" | awk 'NR == 2 { print $4 }')
if [ "$free" -lt "$need" ]; then
    echo "gatelight: $shm has $free MB free, the stack needs $need MB" \
        "(GATELIGHT_SHM_MIN_MB); enlarge it: mount -o remount,size=1G $shm" >&2
    exit 1
fi
echo "gatelight: $shm has $free MB free (needs $need MB)"
