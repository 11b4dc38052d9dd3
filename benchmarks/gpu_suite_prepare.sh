#!/usr/bin/env bash
# Prepares benchmarks/gpu_suite.py's device call, here where pip works (see that file's docstring):
#   .whl/            the wheels the GPU machine's image lacks (it has PyTorch, Lightning, einops, OpenCV, ...)
#   .bench/vggt-ref  the reference's vggt/ and training/ folders, copied from a facebookresearch/vggt checkout
# Both are ignored by git (.git/info/exclude) and travel with `carry: [".whl", ".bench"]`.
set -euo pipefail
checkout=${1:?usage: bash benchmarks/gpu_suite_prepare.sh /path/to/facebookresearch-vggt-checkout}
cd "$(dirname "$0")/.."
for folder in vggt training; do
  [[ -d "$checkout/$folder" ]] || { echo "$checkout has no $folder/: pass a facebookresearch/vggt checkout" >&2; exit 2; }
done
for ignored in /.whl/ /.bench/; do
  grep -qxF "$ignored" .git/info/exclude 2>/dev/null || echo "$ignored" >> .git/info/exclude
done
rm -rf .bench/vggt-ref .whl
mkdir -p .bench/vggt-ref .whl
cp -r "$checkout/vggt" "$checkout/training" .bench/vggt-ref/
# vggt-ft's imports the image lacks (LightningCLI's jsonargparse and its helpers, kornia, zstandard), and the
# reference trainer's (wcmatch, bracex, iopath); versions as tested here (iopath: its newest wheel).
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  --platform manylinux_2_34_x86_64 -d .whl \
  jsonargparse==4.54.0 docstring_parser==0.18.0 typeshed_client==2.15.0 importlib_resources kornia==0.9.2 \
  kornia_rs==0.2.0 zstandard==0.26.0 wcmatch==13.0.1 bracex==3.3 iopath==0.1.9
du -sh .whl .bench
