#!/bin/bash
# A Slurm job array of `prep` workers over one sealed plan. Make the plan first, then submit one array task
# per worker (each computes the shards s with s mod N = i; SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT
# give i and N), and merge when every task is done:
#
#   prep plan --dataset libero --source /data/libero_spatial --weights /models --out /shared/out/spatial
#   sbatch --array=0-15 deploy/slurm/prep-array.sbatch /shared/out/spatial/plan.json
#   prep status --plan /shared/out/spatial/plan.json     # exit 0 when every shard is done
#   prep merge  --plan /shared/out/spatial/plan.json
#
# The output directory must be on a filesystem every node sees. A task that is preempted or killed can be
# requeued (`scontrol requeue JOBID_i`, or submit with --requeue): it skips the shards it committed and
# resumes the others from the per-episode cache. Resubmitting the whole array is safe too.
#
# Environment: PREP (the prep binary; default: `prep` on PATH), PREP_JOBS (threads per task; default: the
# CPUs Slurm gave the task), PREP_DEVICE (the adapter, as `prep run --device` takes it, e.g. "#1"; default:
# $DELTAVLA_DEVICE, else the GPU Slurm assigned: with --gres=gpu:1 (add it below on GPU nodes) the first
# index in CUDA_VISIBLE_DEVICES picks the hardware adapter of that rank, as `prep devices` lists them).
# The output may be an object-store prefix (PLAN=s3://bucket/prefix/plan.json; AWS_* in the environment);
# DELTAVLA_STAGING then names the node-local scratch directory the task computes in.
#SBATCH --job-name=deltavla-prep
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=2
#SBATCH --output=prep-%A_%a.out
#SBATCH --requeue
set -euo pipefail

PLAN=${1:?usage: sbatch --array=0-N prep-array.sbatch PLAN.json}
PREP=${PREP:-prep}
JOBS=${PREP_JOBS:-${SLURM_CPUS_PER_TASK:-1}}
args=(run --plan "$PLAN" --jobs "$JOBS")
if [[ -n "${PREP_DEVICE:-}" ]]; then
  args+=(--device "$PREP_DEVICE")
fi
echo "deltavla prep: array task ${SLURM_ARRAY_TASK_ID:-?} of ${SLURM_ARRAY_TASK_COUNT:-?} on $(hostname), attempt $((${SLURM_RESTART_COUNT:-0} + 1))"
exec "$PREP" "${args[@]}"
