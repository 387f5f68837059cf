#!/usr/bin/env bash
# Issue 11: the checks before motion and the commissioning tools, each from the command line on a
# copy of the shipped configuration.   bash docs/evidence/safestart.sh [cspr-hil executable]
set -u
EXE=${1:-cspr-hil}
T=$(mktemp -d)
CFG=$($EXE --config-dir 2>/dev/null || python3 -c "from cspr_hil.config import DEFAULT_CONFIG_DIR; print(DEFAULT_CONFIG_DIR)")
fresh() { rm -rf "$T/$1"; cp -r "$CFG" "$T/$1"; rm -rf "$T/$1/examples"; echo "$T/$1"; }
js() { python3 -c "import json,sys; d=json.loads(sys.stdin.read().strip().splitlines()[-1]); print({k: d.get(k) for k in sys.argv[1:]})" "$@"; }

echo "== low limits (max_torque_permille = 100): run line --lockstep"
D=$(fresh low); sed -i 's/max_torque_permille = 2000/max_torque_permille = 100/' $D/drives.toml
$EXE run --scenario line --lockstep --json --config $D 2>$T/err | js stop_reason brakes_released stop_displacement_m; echo "exit ${PIPESTATUS[0]}"; tail -3 $T/err

echo "== speed limit (EPOS4, max_motor_speed_rpm = 1300): run line --lockstep"
D=$T/epos4; cp -r "$CFG/examples/epos4" $D; sed -i 's/max_motor_speed_rpm = 6000/max_motor_speed_rpm = 1300/' $D/drives.toml
$EXE run --scenario line --lockstep --json --config $D 2>$T/err | js stop_reason brakes_released; echo "exit ${PIPESTATUS[0]}"; tail -3 $T/err

echo "== 1 kHz with velocity by PDO: run line --lockstep --rate 1000"
$EXE run --scenario line --lockstep --rate 1000 2>&1 | tail -2; echo "exit ${PIPESTATUS[0]}"

echo "== scan --emulate"; $EXE scan --emulate; echo "exit $?"
echo "== check --emulate"; $EXE check --emulate; echo "exit $?"
echo "== check --emulate, drives.toml encoder 4096 (the drive has 131072)"
D=$(fresh enc); sed -i 's/encoder_increments_per_rev = 131072/encoder_increments_per_rev = 4096/' $D/drives.toml
$EXE check --emulate --config $D 2>&1 | tail -4; echo "exit ${PIPESTATUS[0]}"

echo "== commission --emulate (correct rig)"; $EXE commission --emulate 2>&1 | tail -12; echo "exit ${PIPESTATUS[0]}"
echo "== commission --emulate, drive2 mounted inverted, drive3 encoder 524288"
D=$(fresh com); printf '\n[drives.drive2]\nmounting = "inverted"\n[drives.drive3]\nencoder_increments_per_rev = 524288\n' >> $D/emulator.toml
$EXE commission --emulate --config $D 2>&1 | tail -12; echo "exit ${PIPESTATUS[0]}"

echo "== restart with the load held away from home: zero --at-home, then the emulator starts 55 mm away"
D=$(fresh away); $EXE zero --emulate --at-home --config $D 2>&1 | tail -1
sed -i 's/reply_delay_s = 0.0/reply_delay_s = 0.0\nstart_position_m = [0.05, 0.30, -1.02]/' $D/emulator.toml
$EXE run --scenario line --lockstep --json --config $D 2>/dev/null | js stop_reason brakes_released stop_displacement_m; echo "exit ${PIPESTATUS[0]}"
$EXE home --emulate --lockstep --json --config $D 2>/dev/null | tail -1 | cut -c1-300; echo "exit ${PIPESTATUS[0]}"
rm -rf $T
