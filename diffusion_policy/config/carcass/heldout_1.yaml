# Held-out bird (not used for demonstrations): very large, widest legs, aged skin.
description: held-out, very large aged broiler
mass_kg: 2.5
torso_half_size_m: [0.132, 0.094, 0.06]
leg_spacing_m: 0.155
hip_spacing_m: 0.118
thigh_length_m: 0.088
drumstick_length_m: 0.118
drumstick_radius_m: 0.0195
shank_radius_m: 0.0095
hock_radius_m: 0.0145
skin_table_friction: 0.28
pad_friction_range: [0.40, 0.56]
colour_rgba: [0.84, 0.68, 0.56, 1.0]
