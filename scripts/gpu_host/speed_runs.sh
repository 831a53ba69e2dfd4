#!/bin/bash
# The GPU-host measurements of the speed work, one after another on one machine (one GPU):
#   1. startup, cold: fast_td3.py on T1JoystickFlat (with TD3_EXTRA) on a fresh machine, whose
#      compilation caches are empty, until its first metrics row after the first updates
#      (--log-interval 20); it fills the caches for the steps below;
#   2. scripts/benchmark.py at 4096 envs (BENCH_4096_EXTRA, default --buffer-size 2560;
#      BENCH_4096=0 skips it), then at 1024 envs with --profile;
#   3. fast_td3.py on T1JoystickFlat for MAXT s of wall_time_s with the caches now warm (its
#      startup is the warm figure);
#   4. ppo_baseline.py on T1JoystickFlat for MAXT s (PPO=0 skips it).
#
#   bash scripts/gpu_host/speed_runs.sh WAIT_S
# starts the queue once per machine (under setsid, so it outlives the command), then copies what
# it has made to $OUT every 20 s for up to WAIT_S seconds (default 240): startup.txt, the
# benchmark JSON files, the runs' metrics.csv and logs.tgz (logs' tails, configs, GPU use).
# Exit status 0: all finished; 3: still running (call again on the same machine). Run it from the
# repository root with the wheels in .whl/ and the Menagerie stand-in in menagerie/
# (scripts/gpu_host_env.sh). Overrides: MAXT (600), TD3_EVAL (2000 iterations), PPO_EVAL (90), PPO, COLD, BENCH_4096,
# BENCH_4096_EXTRA, BENCH_1024_LAST, TD3_EXTRA, PPO_EXTRA (more flags). TD3=0: only the cold start,
# the 1024- and 4096-env benchmarks and then the warm start (the same probe again).
STATE=/tmp/speed_runs; RUNS=runs/speed_runs
export MAXT TD3 TD3_EVAL PPO_EVAL PPO COLD BENCH_4096 BENCH_4096_EXTRA BENCH_1024_LAST TD3_EXTRA PPO_EXTRA

first_row_after() {  # seconds from $1 (epoch) until $2 has a data row; waits for pid $3
  while kill -0 "$3" 2>/dev/null; do
    [ -f "$2" ] && [ "$(wc -l < "$2")" -ge 2 ] && { echo "$(( $(date +%s%N) / 1000000 - $1 ))"; return; }
    sleep 0.2
  done
  echo "none"
}

# The newest checkpoint's actor and observation normaliser alone, as /tmp/speed_runs/td3_policy.pt
# (a few MB: whole checkpoints are too big to bring back), with a checkpoint's keys so that
# scripts/export_policy.py, play.py and sim2sim.py read it as one. Called by the driver when the
# TD3 run ends and by every poll, so that a machine taken back mid-run still leaves a policy.
extract_policy() {
  local newest; newest=$(ls -t $RUNS/td3*/checkpoints/*.pt 2>/dev/null | head -1)
  [ -n "$newest" ] && [ "$newest" -nt $STATE/td3_policy.pt ] || return 0
  python3 - "$newest" $STATE/td3_policy.$$.tmp <<'PY' >> $STATE/policy.log 2>&1
import sys, torch
checkpoint = torch.load(sys.argv[1], map_location="cpu", weights_only=False)
keep = {k: v for k, v in checkpoint["agent"]["modules"].items() if k.startswith(("actor.", "obs_norm."))}
torch.save({"algorithm": checkpoint["algorithm"], "config": checkpoint["config"], "counters": checkpoint["counters"],
            "agent": {"modules": keep}}, sys.argv[2])
print(sys.argv[1], "->", sum(v.numel() for v in keep.values()), "numbers")
PY
  mv $STATE/td3_policy.$$.tmp $STATE/td3_policy.pt 2>/dev/null
}

if [ "$1" = --drive ]; then
  source scripts/gpu_host_env.sh || { echo "setup failed" > $STATE/done; exit 1; }
  T1="--env T1JoystickFlat --save-buffer never"
  startup_probe() {  # $1: cold or warm; fast_td3.py with the TD3 run's flags until its first row
    local t0=$(( $(date +%s%N) / 1000000 ))
    python3 fast_td3.py $T1 --out $RUNS/$1 --max-wall-time-s 400 --eval-interval 0 \
      --log-interval 20 --save-interval 0 $TD3_EXTRA > $STATE/$1.log 2>&1 &
    local pid=$!
    echo "$1_first_row_ms $(first_row_after $t0 $RUNS/$1/metrics.csv $pid)" >> $STATE/startup.txt
    kill -TERM $pid 2>/dev/null; wait  # the figure is taken: no final evaluation
  }
  bench_1024() { python3 scripts/benchmark.py --env T1JoystickFlatTerrain --num-envs 1024 --profile \
    --out $STATE/bench_1024.json > $STATE/bench_1024.log 2>&1; }
  bench_4096() { [ "${BENCH_4096:-1}" = 1 ] && python3 scripts/benchmark.py --env T1JoystickFlatTerrain \
    --num-envs 4096 --out $STATE/bench_4096.json -- ${BENCH_4096_EXTRA:---buffer-size 2560} > $STATE/bench_4096.log 2>&1; }
  # 1. cold start on a fresh machine, whose compilation caches are empty: it fills them for the steps
  #    below (COLD=0 skips it)
  [ "${COLD:-1}" = 1 ] && startup_probe cold
  # 2. the benchmarks
  if [ "${TD3:-1}" = 0 ]; then  # TD3=0: the benchmarks and the warm start only
    bench_1024; bench_4096; startup_probe warm
    echo finished > $STATE/done; exit 0
  fi
  bench_4096
  [ "${BENCH_1024_LAST:-0}" = 1 ] || bench_1024
  # 3. ten minutes of FastTD3, caches warm
  t0=$(( $(date +%s%N) / 1000000 ))
  python3 fast_td3.py $T1 --out $RUNS/td3 --max-wall-time-s "${MAXT:-600}" --eval-interval "${TD3_EVAL:-2000}" \
    --log-interval 250 --save-interval 2000 $TD3_EXTRA > $STATE/td3.log 2>&1 &
  echo "warm_first_row_ms $(first_row_after $t0 $RUNS/td3/metrics.csv $!)" >> $STATE/startup.txt
  wait $! || python3 fast_td3.py $T1 --out $RUNS/td3_serial --no-overlap --max-wall-time-s "${MAXT:-600}" \
    --eval-interval "${TD3_EVAL:-2000}" --log-interval 250 --save-interval 2000 $TD3_EXTRA > $STATE/td3_serial.log 2>&1
  extract_policy
  [ "${BENCH_1024_LAST:-0}" = 1 ] && bench_1024  # BENCH_1024_LAST=1: after the TD3 run, not before it
  # 4. ten minutes of PPO
  if [ "${PPO:-1}" = 1 ]; then
    python3 ppo_baseline.py --env T1JoystickFlat --out $RUNS/ppo --max-wall-time-s "${MAXT:-600}" \
      --eval-interval "${PPO_EVAL:-90}" $PPO_EXTRA > $STATE/ppo.log 2>&1
  fi
  echo finished > $STATE/done
  exit 0
fi

WAIT=${1:-240}; T0=$(date +%s); OUT=${OUT:-/tmp/speed_runs_out}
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
  extract_policy
  for file in startup.txt bench_1024.json bench_4096.json td3_policy.pt; do [ -f $STATE/$file ] && cp $STATE/$file "$OUT/"; done
  for name in td3 td3_serial ppo; do [ -f $RUNS/$name/metrics.csv ] && cp $RUNS/$name/metrics.csv "$OUT/${name}_metrics.csv"; done
  for log in $STATE/*.log; do tail -c 20000 "$log" > "${log%.log}.tail"; done
  tar czf "$OUT/logs.tgz" --exclude='*.log' --exclude=cold -C / "${STATE#/}" \
    $(ls -d "$PWD"/$RUNS/*/config.yaml 2>/dev/null | sed 's|^/||') 2>/dev/null
  if [ -f $STATE/done ]; then
    echo "all finished: $(cat $STATE/done)"; cat $STATE/startup.txt
    exit 0
  fi
  [ $(( $(date +%s) - T0 )) -ge "$WAIT" ] && break
  sleep 20
done
echo "still running after $WAIT s"; cat $STATE/startup.txt 2>/dev/null
for log in $STATE/*.log; do echo "== $log"; tail -c 400 "$log" | grep -v Warning; echo; done
exit 3
