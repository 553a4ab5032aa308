#!/usr/bin/env bash
# Pack warp-lang (MJX's Warp backend) for the GPU machines, whose image lacks it. Its wheel is 149 MB
# and one device call carries at most 64 MiB, so its library travels xz-compressed in two parts:
#   .warp_a/  about 26 MB: goes with a first call, next to .whl/ (run_gpu_plan.sh keeps it in /tmp);
#   .warp_b/  the rest, the Python files (no tests, examples or CPU compiler) and a checksum: goes
#             with the warp step on the same warm machine (run_gpu_plan.sh mjx_hopper_warp).
# Both folders are git-ignored. Needs internet (pip download) and xz; takes about 3 minutes.
#
#   bash experiments/pack_warp.sh [VERSION]      # default 1.19.0 (measured with mujoco-mjx 3.16.0)
set -euo pipefail
cd "$(dirname "$0")/.."
version="${1:-1.19.0}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

python3 -m pip download -q --no-deps "warp-lang==$version" --platform manylinux_2_28_x86_64 \
  --only-binary=:all: --python-version 3.12 -d "$work"
mkdir "$work/tree"
(cd "$work/tree" && python3 -m zipfile -e "$work"/warp_lang-*.whl .)
xz -T0 -9 -c "$work/tree/warp/bin/warp.so" > "$work/warp.so.xz"
tar -cJf "$work/warp_py.tar.xz" -C "$work/tree" --exclude=warp/bin/warp.so --exclude=warp/bin/warp-clang.so \
  --exclude=warp/examples --exclude=warp/tests warp "warp_lang-$version.dist-info"

rm -rf .warp_a .warp_b
mkdir .warp_a .warp_b
split -b 26000000 -d -a 1 "$work/warp.so.xz" "$work/warp.so.xz.part"
mv "$work/warp.so.xz.part0" .warp_a/
mv "$work"/warp.so.xz.part[1-9] .warp_b/
mv "$work/warp_py.tar.xz" .warp_b/
sha256sum "$work/warp.so.xz" | cut -c1-64 > .warp_b/warp.so.xz.sha256
du -sh .warp_a .warp_b
