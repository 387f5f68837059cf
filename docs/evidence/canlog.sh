#!/usr/bin/env bash
# Issue 15: a CAN log of `cspr-hil run` read by python-can's own tools and replayed with no flags;
# a log cut short and a log of another configuration refused.   bash docs/evidence/canlog.sh [cspr-hil]
set -u
EXE=${1:-cspr-hil}
PY=$(dirname $(command -v $EXE))/python
T=$(mktemp -d)
$EXE run --scenario step --lockstep --can-log $T/step.log --json > /dev/null 2>&1; echo "run exit $?"
echo "== sidecar"; $PY -c "import json,sys; d=json.load(open('$T/step.log.json')); print({k: d[k] for k in ('format', 'version', 'scenario', 'controller', 'rate_hz', 'timing', 'config_digest', 'frames', 'cycles', 'complete', 'stop_reason') if k in d})"
echo "== python -m can.logconvert step.log step.asc"; $PY -m can.logconvert $T/step.log $T/step.asc && head -12 $T/step.asc
echo "== can.LogReader"; $PY - "$T/step.log" <<'PY'
import sys, collections, can
fr = list(can.LogReader(sys.argv[1]))
tx = [m for m in fr if not m.is_rx]
sync = [m.timestamp for m in fr if m.arbitration_id == 0x080]
d = sorted(b - a for a, b in zip(sync, sync[1:]))
print(f"{len(fr)} frames, {len(tx)} transmitted by the gateway (is_rx False), {len(fr) - len(tx)} received; "
      f"SYNC period median {d[len(d) // 2] * 1e3:.3f} ms, min {d[0] * 1e3:.3f}, max {d[-1] * 1e3:.3f} ms")
print("ids sent by the gateway:", sorted({f'{m.arbitration_id:03X}' for m in tx})[:12])
PY
echo "== cspr-hil replay step.log (no flags)"; $EXE replay $T/step.log 2>&1 | tail -6; echo "exit ${PIPESTATUS[0]}"
echo "== cut short (the first 60 % of the lines, sidecar kept)"
cp $T/step.log.json $T/short.log.json; head -n $(( $(wc -l < $T/step.log) * 6 / 10 )) $T/step.log > $T/short.log
$EXE replay $T/short.log 2>&1 | tail -2; echo "exit ${PIPESTATUS[0]}"
echo "== another configuration (T_max changed in a copy of configs/)"
cp -r $($PY -c "from cspr_hil.config import DEFAULT_CONFIG_DIR as d; print(d)") $T/cfg; rm -rf $T/cfg/examples
sed -i 's/tension_max_N = 100.0/tension_max_N = 90.0/' $T/cfg/rig.toml
$EXE replay $T/step.log --config $T/cfg 2>&1 | tail -2; echo "exit ${PIPESTATUS[0]}"
rm -rf $T
