# Chicken 3: large aged bird, wider legs, slicker skin (paper exemplar 3, the hardest).
description: large aged broiler, wider leg spacing, aged (slicker, darker) skin
mass_kg: 2.4
torso_half_size_m: [0.128, 0.09, 0.058]
leg_spacing_m: 0.15
hip_spacing_m: 0.115
thigh_length_m: 0.085
drumstick_length_m: 0.115
drumstick_radius_m: 0.019
shank_radius_m: 0.0095
hock_radius_m: 0.0145
skin_table_friction: 0.28
pad_friction_range: [0.40, 0.58]   # aged skin: closer to the slip boundary
colour_rgba: [0.86, 0.70, 0.58, 1.0]
