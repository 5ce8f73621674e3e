# flexcart rig parameters: Quanser IP02 (active cart) + Linear Flexible Joint (passive cart).
# The one parameters file: the design tools (`flexcart ... --params FILE`) and the plant node
# (parameter `params_file`) read it. SI units throughout. Values from the seed's Appendix A.
#
# Carts are listed in chain order: index 0 is the active, motor-driven cart; the last index is
# the controlled passive cart. Springs/dampers couple neighbours: N carts need N-1 of each.
masses: [0.96, 0.47]            # kg      M1 (cart + weights + wires), M2 (cart + weights)
cart_friction: [0.002, 0.002]   # N*s/m   B1, B2 viscous friction of each cart
spring_stiffness: [142.0]       # N/m     Kf between cart i and i+1
spring_damping: [2.2]           # N*s/m   Bf between cart i and i+1
pinion_radius: 0.00635          # m       rg, motor pinion radius (x1 = rg * theta_g)
gear_ratio: 3.71                # -       N, planetary gearbox (rotor turns N times the pinion)
torque_constant: 0.00767        # N*m/A   Kt
backemf_constant: 0.00767       # V*s/rad Kb
armature_resistance: 2.6        # ohm     Ra
armature_inductance: 0.00018    # H       La
motor_friction: 0.000018        # N*m*s/rad  Bm, motor shaft viscous friction (seed prints N*s/(m*rad))
motor_inertia: 3.9e-07          # kg*m^2  Jm, rotor inertia
travel: 0.814                   # m       Lt, cart travel between the end stops (centred on x = 0)
encoder_resolution: 2.275e-05   # m/count cart encoders: 4096 counts/rev on a 0.01482975 m pinion
encoder_bits: 24                # bit     Q4 counter width (counts wrap at 2^24, signed)
dac_bits: 12                    # bit     Q4 D/A resolution
dac_range: 10.0                 # V       Q4 D/A full scale is +-dac_range
amplifier_gain: 1.0             # V/V     UPM-1503 with the gain-1 cable
voltage_limit: 5.0              # V       motor input voltage range +-voltage_limit
max_current: 1.0                # A       recommended maximum motor current
