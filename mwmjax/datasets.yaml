# Per-dataset settings of the NWM-format datasets (read by mwmjax.dataset_spec.load_dataset_spec).
#
# metric_waypoint_spacing  metres per action unit: action dx, dy = local metres / spacing
#                          (NWM config/data_config.yaml, the values visualnav-transformer uses)
# action_min, action_max   bounds of (dx, dy) in spacing units mapped to [-1, 1]
#                          (NWM's global action_stats: min (-2.5, -4), max (5, 4))
# fps                      frame rate of the stored frames (NWM trains and evaluates at 4 Hz,
#                          config target_fps: 4)
# context_spacing          frames between consecutive context frames (NWM: 1, consecutive frames)
# cem_mu, cem_var_scale    initial mean and scale of the CEM planner's (dx, dy, final yaw)
#                          sample distribution (NWM config/data_hyperparams_plan.yaml);
#                          null where NWM gives none
# aliases                  other names accepted by load_dataset_spec

scand:
  metric_waypoint_spacing: 0.38
  action_min: [-2.5, -4.0]
  action_max: [5.0, 4.0]
  fps: 4
  context_spacing: 1
  cem_mu: [-0.25, 0.0, 0.0]
  cem_var_scale: [0.04, 0.1, 0.1]
  aliases: []

recon:
  metric_waypoint_spacing: 0.25
  action_min: [-2.5, -4.0]
  action_max: [5.0, 4.0]
  fps: 4
  context_spacing: 1
  cem_mu: [-0.1, 0.0, 0.0]
  cem_var_scale: [0.02, 0.1, 0.1]
  aliases: []

tartan_drive:
  metric_waypoint_spacing: 0.72
  action_min: [-2.5, -4.0]
  action_max: [5.0, 4.0]
  fps: 4
  context_spacing: 1
  cem_mu: [0.5, 0.0, 0.0]
  cem_var_scale: [0.07, 0.1, 0.1]
  aliases: [tartandrive, tartan]

sacson:
  metric_waypoint_spacing: 0.255
  action_min: [-2.5, -4.0]
  action_max: [5.0, 4.0]
  fps: 4
  context_spacing: 1
  cem_mu: [-0.33, 0.0, 0.0]
  cem_var_scale: [0.03, 0.1, 0.1]
  aliases: [huron]

go_stanford:
  metric_waypoint_spacing: 0.12
  action_min: [-2.5, -4.0]
  action_max: [5.0, 4.0]
  fps: 4
  context_spacing: 1
  cem_mu: null
  cem_var_scale: null
  aliases: [gostanford]

# The project's built-in world (mwmjax.sim). Not an NWM dataset: spacing and fps are the
# simulator's, the bounds are NWM's (they hold the sim's moves), and the CEM prior is ours:
# dx = 1 spacing unit per frame (normalised 2/7.5 - 1/3 = -0.0667), like NWM's scale for dy, yaw.
sim:
  metric_waypoint_spacing: 0.25
  action_min: [-2.5, -4.0]
  action_max: [5.0, 4.0]
  fps: 4
  context_spacing: 1
  cem_mu: [-0.0667, 0.0, 0.0]
  cem_var_scale: [0.05, 0.1, 0.1]
  aliases: [builtin]
