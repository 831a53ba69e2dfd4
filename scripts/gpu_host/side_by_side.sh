#!/bin/bash
# The three ten-minute GPU-host runs of the Playground, PPO and HumanoidBench-like issues on one
# machine (16 cores, one GPU):
#   cores 0-7: fast_td3.py on T1JoystickFlat for MAXT s, then ppo_baseline.py on it for MAXT s;
#   cores 8-15, from the start: fast_td3.py on HBLike-H1Walk-v0 with 8 workers, MAXT_HB s.
# The T1 runs take turns because sharing the GPU halved FastTD3's env-steps/s (H100, 2026-12-21:
# ~9,000 beside PPO, ~18,000 once PPO stopped), which no longer compares with the report's runs
# alone on a GPU. T1_SHARE=1 runs them at once (~15 minutes of device time for all three, instead
# of ~25).
#
#   bash scripts/gpu_host/side_by_side.sh WAIT_S
# starts the runs once per machine (under setsid, so they outlive the command), then copies the
# three metrics.csv files and side.tgz (configs, log tails, GPU utilisation) to $OUT every 20 s for
# up to WAIT_S seconds (default 240). Exit status 0: all finished; 3: still running (call it again
# at once, on the same machine); 1: setup failed. The runs go on between calls, so short calls cost
# nothing but a transfer, and a machine taken back mid-call loses only that call's files. Run it
# from the repository root with the wheels in .whl/ and the Menagerie stand-in in menagerie/
# (scripts/gpu_host_env.sh). Environment overrides: MAXT (620), MAXT_HB (610), T1_EVAL (2000
# iterations), PPO_EVAL (90 iterations), T1_ENV, HB_ENV, HB_WORKERS (8), CORES_A (0-7), CORES_B
# (8-15), T1_SHARE, *_EXTRA (more flags), GPU_ENV (the setup script).
STATE=/tmp/side_by_side; RUNS=runs/side_by_side
export CORES_A CORES_B MAXT MAXT_HB T1_EVAL PPO_EVAL T1_ENV HB_ENV HB_WORKERS T1_SHARE T1_EXTRA PPO_EXTRA HB_EXTRA
export GPU_ENV

if [ "$1" = --drive ]; then  # the runs themselves (started below under setsid)
  source "${GPU_ENV:-scripts/gpu_host_env.sh}" || { echo "setup failed" > $STATE/done; exit 1; }
  # --save-buffer never: the runs end on --max-wall-time-s, short of --total-steps, where the
  # default (on_stop) writes each replay buffer beside final.pt (~16 GB and 20-40 s for the two);
  # nothing here is resumed on another machine (a new one starts bare), so that time is wasted.
  start() {  # name cores command...
    local name=$1 cores=$2; shift 2
    ( taskset -c "$cores" "$@" > $STATE/$name.log 2>&1; echo $? > $STATE/$name.rc ) &
  }
  start hb_td3 "${CORES_B:-8-15}" python3 fast_td3.py --env "${HB_ENV:-HBLike-H1Walk-v0}" \
    --num-workers "${HB_WORKERS:-8}" --out $RUNS/hb_td3 --max-wall-time-s "${MAXT_HB:-610}" \
    --save-buffer never $HB_EXTRA
  start t1_td3 "${CORES_A:-0-7}" python3 fast_td3.py --env "${T1_ENV:-T1JoystickFlat}" --out $RUNS/t1_td3 \
    --max-wall-time-s "${MAXT:-620}" --eval-interval "${T1_EVAL:-2000}" --log-interval 250 \
    --save-interval 2000 --save-buffer never $T1_EXTRA
  [ "${T1_SHARE:-0}" = 1 ] || wait $!  # the T1 FastTD3 run alone on the GPU first
  start ppo "${CORES_A:-0-7}" python3 ppo_baseline.py --env "${T1_ENV:-T1JoystickFlat}" --out $RUNS/ppo \
    --max-wall-time-s "${MAXT:-620}" --eval-interval "${PPO_EVAL:-90}" $PPO_EXTRA
  wait
  echo finished > $STATE/done
  exit 0
fi

WAIT=${1:-240}; T0=$(date +%s); OUT=${OUT:-/tmp/side_by_side_out}
mkdir -p "$OUT" $STATE $RUNS
if [ ! -f $STATE/started ]; then
  date -u +%FT%TZ > $STATE/started
  { nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv; nproc; } > $STATE/machine.txt 2>&1
  setsid nohup bash "$0" --drive > $STATE/driver.log 2>&1 < /dev/null &
  (while [ ! -f $STATE/done ]; do nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used \
     --format=csv,noheader >> $STATE/gpu_util.csv 2>/dev/null; sleep 10; done) > /dev/null 2>&1 &
  disown -a
fi
while :; do
  for name in t1_td3 ppo hb_td3; do
    [ -f $RUNS/$name/metrics.csv ] && cp $RUNS/$name/metrics.csv "$OUT/${name}_metrics.csv"
    [ -f $STATE/$name.log ] && tail -c 20000 $STATE/$name.log > $STATE/$name.tail
  done
  ls -la $RUNS/*/checkpoints > $STATE/checkpoints.txt 2>&1
  tar czf "$OUT/side.tgz" --exclude='*.log' -C / "${STATE#/}" \
    $(ls -d "$PWD"/$RUNS/*/config.yaml 2>/dev/null | sed 's|^/||') 2>/dev/null
  if [ -f $STATE/done ]; then
    echo "all finished: $(cat $STATE/done)"
    for name in t1_td3 ppo hb_td3; do echo "== $name rc $(cat $STATE/$name.rc 2>/dev/null)"; tail -c 600 $STATE/$name.log; echo; done
    exit 0
  fi
  [ $(( $(date +%s) - T0 )) -ge "$WAIT" ] && break
  sleep 20
done
echo "still running after $WAIT s"
for name in t1_td3 ppo hb_td3; do echo "== $name"; tail -c 300 $STATE/$name.log 2>/dev/null; echo; done
exit 3
