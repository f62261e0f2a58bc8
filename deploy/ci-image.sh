#!/usr/bin/env bash
# Build the `glimpse:ci` image without a registry: a `FROM scratch`-style root filesystem that
# holds the two binaries and exactly the shared libraries `ldd` says they need, imported with
# `docker import`. Used by the multi-host tests (tests/tests/multihost.rs); see deploy/README.md.
#
#   deploy/ci-image.sh [BINARY_DIR] [TAG]     (defaults: target/debug, glimpse:ci)
set -euo pipefail
bin_dir=${1:-target/debug}
tag=${2:-glimpse:ci}
root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT

mkdir -p "$root/usr/local/bin" "$root/tmp" "$root/cache" "$root/state" "$root/etc"
chmod 1777 "$root/tmp"
for bin in glimpse glimpse-worker; do
  [ -x "$bin_dir/$bin" ] || { echo "ci-image: $bin_dir/$bin is missing (cargo build first)" >&2; exit 1; }
  cp "$bin_dir/$bin" "$root/usr/local/bin/$bin"
  # Every library the dynamic loader resolves, at the same path (the loader itself included).
  ldd "$bin_dir/$bin" | awk '{ for (i = 1; i <= NF; i++) if ($i ~ /^\//) print $i }' | while read -r lib; do
    mkdir -p "$root$(dirname "$lib")"
    cp -L "$lib" "$root$lib"
  done
done
echo 'root:x:0:0:root:/:/usr/local/bin/glimpse' > "$root/etc/passwd"
echo 'hosts: files dns' > "$root/etc/nsswitch.conf"
tar -C "$root" -c . | docker import \
  --change 'ENTRYPOINT ["/usr/local/bin/glimpse"]' \
  --change 'EXPOSE 50051 9100' \
  - "$tag" > /dev/null
echo "$tag"
