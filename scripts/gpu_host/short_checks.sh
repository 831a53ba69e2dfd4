#!/bin/bash
# Two short GPU-host checks in one command, for a session with too little device time for
# side_by_side.sh (~400 s with PPO_T=250):
#   cores 0-7: ppo_baseline.py on T1JoystickFlat for PPO_T s of training, evaluated every PPO_EVAL
#     iterations (PPO's first GPU run: env-steps/s, iteration time, evaluation cost);
#   cores 8-15 (SACG=0 skips it): fast_sac.py on HBLike-H1Walk-v0 for STEPS env steps, counting
#     inductor's "skipping cudagraphs" lines (the temperature's foreach Adam caused one until its
#     optimiser was fused).
#
#   OUT=dir PPO_T=250 bash scripts/gpu_host/short_checks.sh
# Writes to $OUT: ppo.log, ppo_metrics.csv, ppo_config.yaml, sacg_summary.txt, sacg_metrics.csv,
# gpu_util.csv. Overrides: PPO_T (250), PPO_EVAL (30), PPO_SLACK (200 s past PPO_T before it is
# stopped; it must cover the set-up and the evaluations, which wall_time_s leaves out: the first
# one took ~85 s on an H200, so 50 s cut the run at 177 s of training), PPO_ENV, SAC_ENV,
# SAC_WORKERS (8), SAC_CORES (8-15), STEPS (76800), GPU_ENV.
OUT=${OUT:-/tmp/short_checks_out}; mkdir -p "$OUT"; T0=$(date +%s)
# run directories of their own, so that a second call on the same warm machine neither meets the
# first call's --out (which the scripts refuse) nor returns its metrics as this call's
PPO_RUN=runs/ppo_short_$T0; SAC_RUN=runs/sacg_$T0

sac_cudagraph_check() {  # fast_sac.py as it is: inductor's "skipping cudagraphs" lines (0 expected)
  TORCH_LOGS=perf_hints python3 fast_sac.py --env "${SAC_ENV:-HBLike-H1Walk-v0}" --num-workers "${SAC_WORKERS:-8}" \
    --total-steps "${STEPS:-76800}" --eval-interval 0 --out $SAC_RUN > /tmp/sacg.log 2>&1
  echo "== fast_sac rc $? skipping_cudagraphs $(grep -c 'skipping cudagraphs' /tmp/sacg.log)"
  grep -m3 'skipping cudagraphs' /tmp/sacg.log
  tail -c 1500 /tmp/sacg.log; echo
  cp $SAC_RUN/metrics.csv "$OUT/sacg_metrics.csv" && tail -2 $SAC_RUN/metrics.csv
}

source "${GPU_ENV:-scripts/gpu_host_env.sh}" || exit 1
# every 10 s: GPU utilisation, and PPO's metrics so far (a call cut short still returns them)
(while :; do nvidia-smi --query-gpu=timestamp,name,utilization.gpu,memory.used --format=csv,noheader \
   >> "$OUT/gpu_util.csv" 2>/dev/null; cp $PPO_RUN/metrics.csv "$OUT/ppo_metrics.csv" 2>/dev/null
   sleep 10; done) &
MONITOR=$!
( timeout -s TERM -k 30 $(( ${PPO_T:-250} + ${PPO_SLACK:-200} )) taskset -c 0-7 python3 ppo_baseline.py \
    --env "${PPO_ENV:-T1JoystickFlat}" --out $PPO_RUN --max-wall-time-s "${PPO_T:-250}" \
    --eval-interval "${PPO_EVAL:-30}" > "$OUT/ppo.log" 2>&1
  echo "ppo rc $? at $(( $(date +%s) - T0 )) s" >> "$OUT/ppo.log"
  cp $PPO_RUN/metrics.csv "$OUT/ppo_metrics.csv"; cp $PPO_RUN/config.yaml "$OUT/ppo_config.yaml" ) &
PPO=$!
if [ "${SACG:-1}" = 1 ]; then
  export -f sac_cudagraph_check; export OUT SAC_ENV SAC_WORKERS STEPS SAC_RUN
  taskset -c "${SAC_CORES:-8-15}" bash -c sac_cudagraph_check > "$OUT/sacg_summary.txt" 2>&1
fi
wait $PPO; kill $MONITOR
echo "total $(( $(date +%s) - T0 )) s"; tail -c 1500 "$OUT/ppo.log"; echo
cat "$OUT/sacg_summary.txt" 2>/dev/null; tail -3 "$OUT/ppo_metrics.csv"
