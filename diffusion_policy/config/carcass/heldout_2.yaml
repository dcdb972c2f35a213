# Held-out bird: small, narrow legs, fresh wet skin.
description: held-out, small wet broiler with narrow leg spacing
mass_kg: 1.5
torso_half_size_m: [0.1, 0.074, 0.046]
leg_spacing_m: 0.125
hip_spacing_m: 0.095
thigh_length_m: 0.07
drumstick_length_m: 0.095
drumstick_radius_m: 0.0155
shank_radius_m: 0.0085
hock_radius_m: 0.013
skin_table_friction: 0.3
pad_friction_range: [0.42, 0.62]
colour_rgba: [0.97, 0.86, 0.75, 1.0]
