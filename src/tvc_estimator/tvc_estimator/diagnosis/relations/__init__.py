"""Subsystem relations: each subsystem's own equation, fed with the *measured* signals at its
boundary, so that a mismatch shows up in the subsystem that causes it and nowhere else (the
closed loop spreads it everywhere).

==================  ==========================================================  =================
subsystem           relation (SI, the simulator's own discretisation)           signal
==================  ==========================================================  =================
motor_electrics     I measured vs. L I' = V - R I - k_b v1/N driven by the      motor_current
                    applied voltage the model file's voltage channel gives
actuator_mechanics  m1 v1' = k_t I/N - b1 v1 - F_t - friction, motor force vs.  motor_current
                    load-cell force (friction, gear backlash)
transmission        F_t = k (x1 - x2) (+ play, k3, offset, load-cell delay)     load_force
pendulum            m2 x2'' = F_t + F_h d2/d1 - b2 x2' - k2 x2 (- mode)         pendulum_position
controller          recorded current command vs. the controller model re-run    current_command
                    on the recorded sensors (current-command saturation)
sensors             logged voltage vs. the file's voltage channel for the       motor_voltage
                    re-run's command (commanded, or after the drive's clip)
==================  ==========================================================  =================

A relation's residual is white sensor noise when the model is right; its expected noise
level is propagated from the sensor noise estimated from the data
(:mod:`tvc_estimator.diagnosis.noise`). Each takes a
:class:`~tvc_estimator.diagnosis.prepared.Prepared` recording and a model and returns a
:class:`~tvc_estimator.diagnosis.prepared.Relation`.

Modules (imports run down this list, never up)
----------------------------------------------
transmission  ``F_t = k (x1 - x2)``; the load force with the model's sensor effects removed
              (:func:`~.transmission.true_load_force`, which the others read)
gear_play     the gear-backlash motor model (hybrid contact / free flight)
electrics     the motor electrics relation (through the gear model when there is play)
mechanics     the actuator force balance: friction, stick, play, the stand-in noise
pendulum      the pendulum balance with a mode on the force side; its analytic noise
smoother      the string pot fused with the pendulum's dynamics (RTS smoother)
controller    the controller re-run on the recorded sensors: the current command and the
              voltage channel
"""
