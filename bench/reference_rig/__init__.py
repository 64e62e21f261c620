"""A second, independent simulator of the paper's TVC test rig, used only to make benchmark data.

The suite's own plant simulator (``tvc_plant_sim``) is the model the estimator and the
diagnosis re-simulate; scoring them on data it made is an "inverse crime". This package writes
the rig again from the paper (Schinstock, Scott, Haskew; ``shared/paper``) and its notes,
importing nothing of ``tvc_plant_sim``, ``tvc_controller`` or the estimator's model, diagnosis
and experiments code. What it shares with the suite is only the interface a real rig is logged
in: the paper's SI table (``tvc_common.paper``), the topic contract (``tvc_common.contract``)
and the bag writer (``tvc_estimator.recording.bag.write_bag``).

Where it differs from the suite on purpose (each is a way real rigs differ):

- continuous-time integration: fixed-step classical Runge-Kutta (RK4) at ten or more steps
  per control period on the whole state, the analog current loop included (never an exact
  zero-order-hold discretisation);
- an analog PI current loop (the paper's transimpedance amplifier) or a digital one at its
  own rate; backward- or forward-Euler integrators; a filtered derivative;
- the control loop at 5 kHz, the log at 1 kHz (per topic rates and stamp jitter allowed);
- sensors with their own quantisation and noise, a logged-channel offset on the current;
- per-configuration damping: the detached pendulum swings on its pivot alone, far less
  damped than the attached b2, which includes the clevis;
- a LuGre friction model (Coulomb, static and Stribeck) for stick-slip;
- linear parameters drawn a few percent off nominal, every draw seeded.

Modules: :mod:`.model` (the two-mass rig and its hidden effects), :mod:`.controller` (PID
position, PI current, DFF), :mod:`.commands` (command shapes), :mod:`.integrate` (the loop and
RK4), :mod:`.sensors` (sensor chains and the logger), :mod:`.campaign` (the paper's
experiments as a campaign, the truth labels) and ``__main__`` (the command line).
"""

__all__ = ["model", "controller", "commands", "integrate", "sensors", "campaign"]
