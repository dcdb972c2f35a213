# Chicken 1: medium fresh broiler (paper exemplar 1).
description: medium fresh broiler, normal skin
mass_kg: 1.9
torso_half_size_m: [0.115, 0.082, 0.052]
leg_spacing_m: 0.14
hip_spacing_m: 0.105
thigh_length_m: 0.078
drumstick_length_m: 0.105
drumstick_radius_m: 0.017
shank_radius_m: 0.009
hock_radius_m: 0.014
skin_table_friction: 0.35
pad_friction_range: [0.42, 0.62]   # fresh skin on the chevron pads
colour_rgba: [0.95, 0.82, 0.70, 1.0]
