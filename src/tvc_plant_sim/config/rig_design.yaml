# Design data of the simulated rig (SI), for eq. (1), (2), (8), (12): tvc-estimate --design.
# Chosen so that eq. (1) gives the paper's m1 = 13.8 lb s^2/in and eq. (2) N = 0.0062 in/rad.
J_m: 4.9e-5      # motor armature [kg m^2]
J_g1: 3.36e-6    # gear 1, on the motor [kg m^2]
J_s: 1.8e-4      # screw [kg m^2]
J_g2: 2.0e-5     # gear 2, on the screw [kg m^2]
n1: 15           # teeth, gear 1
n2: 77           # teeth, gear 2
lead: 5.08e-3    # screw lead [m/rev] (0.2 in)
J_p: 78.807      # pendulum about its pivot [kg m^2] = m2 d1^2
d1: 0.5          # actuator arm [m]
m_p: 150.0       # pendulum mass [kg]
d_cg: 0.6        # pivot to c.g. [m]
