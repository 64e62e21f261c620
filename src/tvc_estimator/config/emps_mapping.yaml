# tvc-import mapping for the EMPS benchmark (DATA_EMPS.mat: Maxon DC motor + ball screw + load
# in translation, 1 kHz, 24.84 s; see ../shared/data/emps/README.md). Keep it identical to
# tvc_estimator.importer.EMPS_MAPPING (test_importer checks).
#
#   tvc-import ../shared/data/emps/DATA_EMPS.mat \
#       --mapping src/tvc_estimator/config/emps_mapping.yaml --out out/bags/emps
#
# EMPS measures no force: the drive force is the recorded controller voltage vir [V] times
# gtau [N/V]. The signal table has no drive-force signal, so vir goes to motor_voltage and
# gtau into the description (drive_gain_N_per_V).
format: mat
time: {variable: t, scale: 1.0, uniform: auto}   # s; 1 kHz with +-2e-8 s jitter -> exact grid
signals:
  actuator_position: {variable: qm, scale: 1.0}  # measured position, load side [m]
  position_command:  {variable: qg, scale: 1.0}  # reference position [m]
  motor_voltage:     {variable: vir, scale: 1.0} # controller output / drive voltage [V]
nan: error
description:
  rig: rigid
  source: EMPS
  experiment: rigid_axis            # IDIM-LS + closed loop (tvc-emps); not one of the paper's experiments
  drive_gain_N_per_V: {variable: gtau}           # 35.15065 N/V
  drive_force: "motor_voltage * drive_gain_N_per_V"
  controller:
    kind: cascaded_p_pv
    kp: {variable: kp}                           # 160.18 1/s
    kv: {variable: kv}                           # 243.45 V/(m/s)
    v_saturation_V: 10.0
    period_s: 0.001
    law: "v = kp*kv*(qg - qm) - kv*dq; dq(k) = (qf(k)-qf(k-1))/dt, qf(k) = 0.5*qm(k) + 0.5*qm(k-1)"
  # smallest step of qm in the file (50000 counts/rev per the README): used to quantise the
  # simulated position the simulated controller reads
  encoder_resolution_m: 5.0e-8
  citation: "A. Janot, M. Gautier, M. Brunot, Data Set and Reference Models of EMPS, Nonlinear System Identification Benchmarks workshop, 2019"
