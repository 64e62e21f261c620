# The paper's rig in SI, generated from tvc_common/paper.py (the one table).
# Regenerate: python -m tvc_estimator.model.paper_params src/tvc_plant_sim/config/paper.yaml
# null = infinity (no limit). Sections are ROS 2 node names: use with --params-file.
tvc_plant_sim:
  ros__parameters:
    rig: pendulum
    attachment: attached
    m1: 2416.750326401374
    m2: 315.22830344365747
    b1: 25218.264275492595
    b2: 10507.610114788582
    spring_rate: 8406088.091830865
    spring_damping: 0.0
    d1: 0.5
    d2: 1.0
    m_p: 150.0
    d_cg: 0.6
    gravity_spring: false
    gravity_spring_rate: 0.0
    load_mass: 0.0
    R: 0.38
    L: 0.00031
    k_t: 0.08050169068217689
    k_b: 0.0807
    N: 0.00015748
    brace_stiffness: 500000000.0
    gear_backlash: 0.0
    gear_motor_fraction: 0.87
    gear_mesh_stiffness: 2000000000.0
    mount_backlash: 0.0
    coulomb_friction: 0.0
    static_friction: 0.0
    stick_velocity: 1.0e-05
    friction_asymmetry: 0.0
    coulomb_asymmetry: 0.0
    nonlinear_stiffness: 0.0
    force_offset: 0.0
    voltage_limit: null
    actuation_delay: 0.0
    mode_frequency: 0.0
    mode_damping: 0.02
    mode_mass_ratio: 0.1
    hard_stop: 0.06
    hard_stop_stiffness: 1000000000.0
    hard_stop_damping: 200000.0
    seed: 0
    current_noise: 0.0
    current_offset: 0.0
    load_noise: 0.0
    position_noise: 0.0
    resolver_bits: 0
    screw_lead: 0.00508
    sensor_delay: 0.0
    substeps: 0
tvc_controller:
  ros__parameters:
    k_p: 2695.6692913385828
    k_i: 6827.952755905512
    k_d: 166.14173228346456
    k_pi: 0.2922
    k_ii: 358.14
    k_f: 0.21936856667669752
    p_f: 1633.0
    derivative_on: error
    current_limit: 30.0
    voltage_limit: 150.0
    stroke_limit: 0.05
    rate_limit: 0.25
