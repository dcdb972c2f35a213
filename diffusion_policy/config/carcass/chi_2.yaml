# Chicken 2: small fresh bird, legs a little closer together (paper exemplar 2).
description: small fresh broiler, narrower leg spacing
mass_kg: 1.6
torso_half_size_m: [0.105, 0.076, 0.048]
leg_spacing_m: 0.13
hip_spacing_m: 0.098
thigh_length_m: 0.072
drumstick_length_m: 0.098
drumstick_radius_m: 0.016
shank_radius_m: 0.0085
hock_radius_m: 0.0135
skin_table_friction: 0.35
pad_friction_range: [0.42, 0.62]
colour_rgba: [0.96, 0.84, 0.72, 1.0]
