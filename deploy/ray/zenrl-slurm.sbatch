#!/bin/bash
# zenrl on a Slurm allocation (docs/scale-out.md, "On a Ray cluster"): a Ray head on the first
# node, a Ray worker on every other, then `zenrl up --ray` and one training job.
#   sbatch deploy/ray/zenrl-slurm.sbatch experiments/emitter/ppo.toml
#SBATCH --job-name=zenrl
#SBATCH --nodes=3
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --time=02:00:00
set -euo pipefail
EXPERIMENT=${1:-experiments/cartpole/ppo.toml}
ACTORS=${ACTORS:-$(( (SLURM_JOB_NUM_NODES - 1) * SLURM_CPUS_PER_TASK / 2 + 2 ))}
source .venv/bin/activate  # `make test` or `pip install -e '.[ray]'` made it

nodes=($(scontrol show hostnames "$SLURM_JOB_NODELIST"))
head=${nodes[0]}
head_ip=$(srun --nodes=1 --ntasks=1 -w "$head" hostname --ip-address | awk '{print $1}')
port=6379

srun --nodes=1 --ntasks=1 -w "$head" \
  ray start --head --node-ip-address="$head_ip" --port=$port \
    --num-cpus="$SLURM_CPUS_PER_TASK" --resources='{"zenrl_head": 1}' \
    --include-dashboard=false --disable-usage-stats --block &
sleep 15
for node in "${nodes[@]:1}"; do
  srun --nodes=1 --ntasks=1 -w "$node" \
    ray start --address="$head_ip:$port" --num-cpus="$SLURM_CPUS_PER_TASK" --block &
done
# Every node in the cluster before zenrl places its actors (bounded: 5 minutes, then give up).
for _ in $(seq 150); do
  alive=$(python -c "import ray; ray.init(address='$head_ip:$port', log_to_driver=False); \
print(sum(n['Alive'] for n in ray.nodes()))" 2>/dev/null || echo 0)
  [ "$alive" -ge "$SLURM_JOB_NUM_NODES" ] && break
  sleep 2
done
[ "$alive" -ge "$SLURM_JOB_NUM_NODES" ] || { echo "only $alive Ray nodes joined" >&2; exit 1; }

export ZENRL_VAR_DIR=${ZENRL_VAR_DIR:-$PWD/var/slurm-$SLURM_JOB_ID}
zenrl up --ray "$head_ip:$port" --actors "$ACTORS"
zenrl cluster status --address "$head_ip:$port"
zenrl train "$EXPERIMENT" --ray "$head_ip:$port"
zenrl cluster down --address "$head_ip:$port"
