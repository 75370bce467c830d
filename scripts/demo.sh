#!/usr/bin/env bash
# The main job, end to end on built-in defaults (README, first command):
#   1. set up the environments                         (scripts/setup.sh)
#   2. render a small procedural dataset with Blender   (python -m datagen render)
#   3. write its contact sheet and turntables           (python -m datagen preview)
#   4. train the Occupancy Networks baseline briefly    (python -m core train onet)
#   5. reconstruct the test split into bundles          (python -m core reconstruct)
#   6. evaluate them                                    (python -m core eval)
#   7. the same test split with the ConvONet that ships in models/ (no training: --model)
#   8. the same test split surfaced by Shape As Points from 3,000 noisy points (no training)
#   9. SRN: novel views of an unseen mug from 2 of its views, with the SRN that ships in models/
#      (few-shot: a latent fitted, the networks frozen), and a short single-scene SRN training curve
#  10. import the bundles and their cameras into Blender, save a .blend and render it (the add-on)
# Same seed, same result: a fixed iteration count (not a time budget), two torch threads, and the
# AVX2 code paths of ATen, MKL and oneDNN whatever the CPU offers (their AVX-512 kernels round
# differently, so an AVX-512 machine and an AVX2 one would otherwise train different models).
# Rerunning resumes: finished renders are kept, training continues from its checkpoint.
# Everything lands in out/demo (override with NS_DEMO_OUT); the pictures are listed at the end.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
NS_SKIP_BPY5=1 bash scripts/setup.sh
py=.venv/bin/python
export OMP_NUM_THREADS=2 MKL_NUM_THREADS=2
export ATEN_CPU_CAPABILITY=avx2 MKL_CBWR=AVX2 ONEDNN_MAX_CPU_ISA=AVX2
out="${NS_DEMO_OUT:-out/demo}"
iterations="${NS_DEMO_ITERATIONS:-100}"
mkdir -p "$out"

step() { printf '\n=== %s\n' "$*"; }

step "1/10 render the dataset ($out/dataset)"
$py -m datagen render "$out/dataset" --classes chair,table,mug,lamp --instances 6 --views 16 --seed 0

step "2/10 contact sheet and turntables"
$py -m datagen preview "$out/dataset"

step "3/10 train ONet for $iterations iterations (about 6 minutes on 2 cores)"
resume=()
[ -f "$out/onet/checkpoint.pt" ] && resume=(--resume)
$py -m core train onet --dataset "$out/dataset" --out "$out/onet" "${resume[@]}" \
  --iterations "$iterations" --validate-every 50 --checkpoint-every 50 --threads 2 \
  --val-points 20000 \
  --batch-size 16 --lr 1e-3 --model.c-dim 128 --model.encoder-hidden 128 --model.decoder-hidden 128 --data.n-points 1024
# (a CPU-sized ONet: the paper's c_dim 512 / hidden 512 runs at ~0.3 it/s on 2 cores; see BENCHMARKS.md)

step "4/10 reconstruct the test split"
$py -m core reconstruct --checkpoint "$out/onet/model_best.pt" --dataset "$out/dataset" --split test \
  --out "$out/bundles" --threads 2

step "5/10 evaluate"
$py -m core eval --checkpoint "$out/onet/model_best.pt" --dataset "$out/dataset" --split test \
  --out "$out/eval" --threads 2

step "6/10 the shipped ConvONet (models/convonet-objects) on the same test split: bundles and metrics"
# Trained by scripts/ship_model.py on seed-1 instances (none of this seed-0 dataset); its model
# card is models/convonet-objects/README.md.
$py -m core eval --model convonet-objects --dataset "$out/dataset" --split test \
  --out "$out/convonet" --bundles --threads 2

step "7/10 Shape As Points on the same test split from 3,000 noisy points: bundles and metrics"
# Optimisation-based SAP needs no model: a sphere of oriented points is fitted to each input
# cloud by the Chamfer distance through the differentiable Poisson solver; grids 32 and 64 here
# (the CPU-sized schedule; the default adds 60 steps at 128^3, see docs/BENCHMARKS.md).
$py -m core eval --method sap --dataset "$out/dataset" --split test --out "$out/sap" --bundles \
  --threads 2 -o grids=32,64 -o steps=100,100

step "8/10 SRN: novel views of an unseen mug from 2 of its views (models/srn-mugs), and a training curve"
# Three plain mugs of seed 0 at 64 px, the model's kind of data (it trained on seed-4 mugs); the
# test one is unseen: a fresh latent is fitted to views 0 and 1, its other 14 views rendered,
# a mesh made from their depth, and a turntable. Then a single-scene SRN trains briefly on the
# train mug for its curve (the shipped model's own curve is models/srn-mugs/training_curve.png).
$py -m datagen render "$out/srn-mugs" --classes mug --instances 3 --views 16 --resolution 64 \
  --texture none --seed 0 --points 20000 --surface-points 20000 --no-progress
$py -m core eval --model srn-mugs --dataset "$out/srn-mugs" --split test --out "$out/srn" --bundles \
  --threads 2 -o shots=2 -o turntable=4
resume=()
[ -f "$out/srn-single/checkpoint.pt" ] && resume=(--resume)
$py -m core train srn --dataset "$out/srn-mugs" --out "$out/srn-single" "${resume[@]}" --model.single-scene \
  --iterations 100 --validate-every 20 --checkpoint-every 50 --threads 2 --lr 1e-3 \
  --model.phi-hidden 64 --model.generator-hidden 64 --model.init-depth 1.0 --no-progress-bar
step "9/10 import into Blender: scene.blend and scene.png (ConvONet's reconstructions)"
mapfile -t bundles < <(find "$out/convonet/bundles" -name bundle.json -printf '%h\n' | sort)
$py blender_addon/cli.py export-scene "${bundles[@]}" --blend "$out/scene.blend" --png "$out/scene.png"

step "10/10 done: the pictures"
for f in "$out"/dataset/preview/contact_sheet.png "$out"/onet/*.png "$out"/bundles/*/*/preview.png \
         "$out"/convonet/bundles/*/*/preview.png "$out"/sap/bundles/*/*/preview.png \
         "$out"/srn/bundles/*/*/preview.png "$out"/srn/bundles/*/*/views/marcher_steps.png \
         "$out"/srn-single/training_curve.png "$out"/scene.png; do
  [ -f "$f" ] && echo "  $f"
done
echo "  metrics: $out/eval/metrics.md (ONet, 100 iterations), $out/convonet/metrics.md (shipped ConvONet),"
echo "           $out/sap/metrics.md (SAP, no training), $out/srn/metrics.md (SRN 2-shot PSNR/SSIM"
echo "           beside the mean-colour and nearest-view baselines)"
