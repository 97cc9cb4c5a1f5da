# Phase I training (Algorithm 1, stages a-c) for `physreflect train phase1 --config params/train.yaml`.
# Keys are Phase1Config fields (physreflect_ros/core/phase1_config.py); the -CT ablation is the same file
# with --ct (lambda_cyc = 0). Reproduction commands and wall times: models/README.md. Options measured
# and not adopted (lr_decay, policy_gripper_head, policy_task_balance, policy_tasks) were retired to
# docs/experiments.md ("2026-12-18: retired Phase I options").
phase1:
  seed: 0
  horizon: 8                  # H of the policy's segments and of E_feas
  batch_size: 256
  lr: 0.001
  weight_decay: 0.0
  grad_clip: 1.0
  epochs_joint: 40            # (a) policy + F + G on D_mix (the policy NLL was still falling at 20)
  epochs_refine: 10           # (b) F + G on D_hq
  epochs_align: 2             # (c) policy under lambda_feas * E[E_feas], F/G frozen
  align_lr: 0.0001            # (c) fine-tunes: at lr 1e-3 the 32-sample batches undid stage (a)'s fit
  # (a) the policy leaves stage (a) with an exponential moving average of its weights (decay per
  # step); F, G and tau_E are the same with or without it. Base on 150 dev episodes, previous data:
  # 58.7% with it vs 50.0% without at 40 epochs, but 28.7% vs 42.0% at 20; policies from different
  # data or random streams spread as much (19-59%), so this is one draw, not an established gain
  policy_ema: 0.999
  align_steps_per_epoch: 100
  align_batch_size: 32
  align_samples_per_component: 2
  lambda_dyn: 1.0
  lambda_inv: 1.0
  lambda_cyc: 1.0             # 0 = -CT
  # L_cyc also along F's own 8-step rollout of recorded segments (the predicted states E_feas scores),
  # not only on recorded one-step transitions: the one-step cycle is nearly implied by L_dyn + L_inv,
  # and with it alone -CT's energy was as well calibrated as full's (AUROC 0.9974 vs 0.9971)
  cycle_horizon: 8
  lambda_feas: 0.01
  hidden: [128, 128]          # F and G: 2x128 keeps K=64,H=8 scoring under 2 ms on one core
  policy_hidden: [256, 256]
  n_components: 5
  text_dim: 64
  policy_data: hq             # (a) L_policy batches from the D_hq training split (expert only); F/G on D_mix
  # hidden from the policy: they echo the previous action, and a cloned policy that sees them copies
  # its last action (tcp velocity ~ last delta; last gripper command) instead of reacting to the scene
  policy_ignored_fields: [ee_vel.x, ee_vel.y, ee_vel.z, gripper.command]
  # also seen as tanh(x / 2 cm): after normalization a 1 cm alignment error was ~0.1 std and the cloned
  # policy's lateral correction did not respond to it at all (probe: 0.0001 m of action per 3 cm of error)
  policy_fine_fields: [obj0.rel_ee.x, obj0.rel_ee.y, obj0.rel_ee.z, obj0.rel_goal.x, obj0.rel_goal.y, obj0.rel_goal.z,
                       obj1.rel_ee.x, obj1.rel_ee.y, obj1.rel_ee.z, obj1.rel_goal.x, obj1.rel_goal.y, obj1.rel_goal.z]
  policy_fine_scale: 0.02
  # four of the five tasks end on the gripper's release, in the last recorded step: with only full
  # 8-step segments the policy never trained one that starts at the release (P(open) 0-3% at the
  # expert's shelf release state). hold: a segment starts at every step, padded past the end with a
  # hold (zero motion, last gripper command); docs/experiments.md, 2026-12-16
  policy_end_padding: hold
  # a DAgger round from a trained policy: init_from a checkpoint.pt (policy, F, G and normalization;
  # other network shapes are refused). Eight fine-tunes of these checkpoints were measured and not
  # adopted (docs/experiments.md, 2026-12-17, "where these checkpoints stand")
  init_from: ""               # "" = a fresh init
  tau_e_quantile: 0.95        # tau_E = 95% quantile of held-out executed expert segment energies
  tau_delta_quantile: 0.95    # tau_delta = 95% quantile of held-out one-step discrepancy norms
  tau_delta_scale: delta_std  # discrepancies divided per dim by the state-delta std (normalized units)
  holdout_fraction: 0.1       # whole D_hq episodes held out for calibration and `train eval`
