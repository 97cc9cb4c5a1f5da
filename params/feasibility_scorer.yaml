# Parameters of the feasibility_scorer node (defaults as declared in physreflect_ros/nodes/feasibility_scorer.py).
feasibility_scorer:
  ros__parameters:
    # folder holding full/ and ct/ checkpoints (relative to the working directory)
    models_dir: "models"
    # ablation variant of the loop (one of: base, no_reflection, no_feasibility, no_cycle_training, full)
    variant: "full"
    # candidates per sampling attempt (K) [1, 1024]
    k: 16
    # actions per candidate segment (H) [1, 64]
    horizon: 8
    # actions executed per decision (receding horizon) [1, 64]
    execute_steps: 1
    # sampling temperature [0.01, 10.0]
    temperature: 1.0
    # resampling attempts when min E > tau_E [0, 20]
    max_resamples: 2
    # what to execute when no attempt is feasible: relax (lowest energy seen), hold, or policy (the policy's own first candidate) (one of: relax, hold, policy)
    fallback: "policy"
    # multiply the checkpoint's tau_E [0.01, 100.0]
    tau_e_scale: 1.0
    # which candidate under tau_E: argmin (Algorithm 2) or first_feasible (the first in the policy's sampling order) (one of: argmin, first_feasible)
    selection: "first_feasible"
    # guidance from the rule reflector or the learned R_omega of `train phase2` (one of: rule, learned)
    reflector: "rule"
    # train phase2 output folder (reflector.pt, policy.pt) used when reflector is learned
    reflector_path: "models/reflector"
    # configure (load the models) and activate on start (no lifecycle manager needed)
    autostart: true
    # EnergyReport carries s_hat of every candidate (else the chosen one)
    publish_all_predictions: false
