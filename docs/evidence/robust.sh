#!/usr/bin/env bash
# Issue 13: plant mass +-10 % (stop displacement, line RMS offline and over CAN with the mass
# estimate on), identify on mass +10 %, J +30 %, f_v x2, Coulomb 0.02 N m from a CAN log and from
# an offline time series, the lemniscate.   bash docs/evidence/robust.sh [cspr-hil executable]
set -u
EXE=${1:-cspr-hil}
T=$(mktemp -d)
CFG=$(python3 -c "from cspr_hil.config import DEFAULT_CONFIG_DIR; print(DEFAULT_CONFIG_DIR)" 2>/dev/null || $(dirname $EXE)/python -c "from cspr_hil.config import DEFAULT_CONFIG_DIR; print(DEFAULT_CONFIG_DIR)")
js() { python3 -c "import json,sys; d=json.loads(sys.stdin.read().strip().splitlines()[-1]); print({k: d.get(k) for k in sys.argv[1:]})" "$@"; }
plant() { rm -rf "$T/$1"; cp -r "$CFG" "$T/$1"; rm -rf "$T/$1/examples"; sed -i "s|^# mass_kg = 3.2|$2|" "$T/$1/rig.toml"; echo "$T/$1"; }

for m in 2.646 2.94 3.234; do
  D=$(plant m$m "mass_kg = $m")
  echo "== plant mass $m kg (nominal 2.94)"
  echo -n "  sim line:        "; $EXE sim --scenario line --json --config $D --out $T/o 2>/dev/null | js rms_contour_error_m mass_estimate_kg
  echo -n "  run line (CAN):  "; $EXE run --scenario line --lockstep --json --config $D 2>/dev/null | js rms_contour_error_m stop_displacement_m tension_bounds_held mass_estimate_kg
done

D=$(plant ident "mass_kg = 3.234\ninertia_kgm2 = [3.38e-5, 3.38e-5, 3.38e-5]\nviscous_friction_Nms_per_rad = [1e-2, 1e-2, 1e-2]")
sed -i 's/^coulomb_friction_Nm = .*/coulomb_friction_Nm = [0.02, 0.02, 0.02]/' $D/rig.toml
echo "== identify: plant mass 3.234 kg, J 3.38e-5 kg m2, f_v 1e-2 N m s/rad, Coulomb 0.02 N m"
grep -A8 '^\[plant\]' $D/rig.toml | grep -v '^#'
$EXE run --scenario identify --lockstep --can-log $T/ident.log --config $D >/dev/null 2>&1; echo "  run exit $?"
echo -n "  from the CAN log:       "; $EXE identify $T/ident.log --json --config $D 2>/dev/null | js mass_kg inertia_kgm2 viscous_friction_Nms_per_rad coulomb_friction_Nm
$EXE sim --scenario identify --config $D --out $T/simid >/dev/null 2>&1
echo -n "  from sim --out (npz):   "; $EXE identify $(find $T/simid -name timeseries.npz | head -1) --json --config $D 2>/dev/null | js mass_kg inertia_kgm2 viscous_friction_Nms_per_rad coulomb_friction_Nm

echo "== lemniscate 6 s"
for c in mpc-ei mpc-ei-plus; do
  echo -n "  sim $c: "; $EXE sim --scenario lemniscate --controller $c --json --out $T/l 2>/dev/null | js rms_contour_error_m max_contour_error_m tension_min_N tension_max_N tension_bounds_held
  echo -n "  run $c: "; $EXE run --scenario lemniscate --controller $c --lockstep --json 2>/dev/null | js rms_contour_error_m max_contour_error_m tension_min_N tension_max_N tension_bounds_held
done
echo "== lemniscate in 3 s"
sed 's/move_s = 6.0/move_s = 3.0/' $CFG/scenarios/lemniscate.toml > $T/lem3.toml; grep -n move_s $T/lem3.toml
$EXE run --scenario $T/lem3.toml --lockstep 2>&1 | tail -1; echo "exit ${PIPESTATUS[0]}"
rm -rf $T
