# tvc-estimate mapping for the campaigns of bench/reference_rig (python -m bench.reference_rig,
# its default --names foreign): the rig logs the suite's topics, so no signals: section; it
# names its experiments in its own words, mapped here to the suite's. Glob patterns, matched
# against each recording's description name first, then its file name; first match wins.
#
#   tvc-estimate out/refrig/null_1/*/ --mapping src/tvc_estimator/config/reference_rig_mapping.yaml \
#       --design src/tvc_plant_sim/config/rig_design.yaml --out out/refrig_est
#
# Without this file every run is recognised from what it holds instead (tvc_estimator
# .experiments.recognise), and the step is refused.
experiments:
  triangle*: friction            # constant-velocity position triangles (Fig. 6, 7)
  free_swing: decrement          # pendulum released from 20 mm, actuator detached (eq. 13, 14)
  braced: spring_braced          # slow current triangle on the braced pendulum
  sweep: resonance               # current log-chirp 3-70 Hz (eq. 15-20)
  stepped_sine*: verification    # closed-loop stepped sine, DFF off and on (Fig. 8, 11)
  ring_down: hammer              # hammer blows, position held (Fig. 9, 10)
  step: skip                     # a 2 mm position step: none of the suite's experiments
