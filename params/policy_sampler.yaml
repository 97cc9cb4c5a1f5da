# Parameters of the policy_sampler node (defaults as declared in physreflect_ros/nodes/policy_sampler.py).
policy_sampler:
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
    # policy backend: builtin = the checkpoint's policy; openvla, openvla_oft, http = a policy server (http: mapped by the http_* parameters) (one of: builtin, openvla, openvla_oft, http)
    policy_backend: "builtin"
    # base URL of the policy server (POSTs go to URL + /act); keep it on loopback and reach a GPU host through an SSH tunnel
    policy_url: "http://127.0.0.1:8000"
    # timeout of one request to the policy server (s) [0.01, 600.0]
    policy_timeout_s: 2.0
    # extra attempts after a refused, timed-out or HTTP 5xx request [0, 10]
    policy_retries: 1
    # wait before the first retry, doubled for each further one (s) [0.0, 60.0]
    policy_backoff_s: 0.1
    # failed calls in a row that open the circuit breaker (calls then fail fast) [1, 1000]
    breaker_failures: 3
    # how long the open breaker fails calls before it lets a probe through (s) [0.0, 3600.0]
    breaker_cooldown_s: 5.0
    # openvla: dataset statistics the server de-normalizes actions with ('' = its default)
    unnorm_key: ""
    # side of the square camera image sent to the server (px) [16, 1024]
    image_size: 256
    # use a camera image taken at most this long before the state (s); 0 = only images newer than the state [0.0, 60.0]
    image_max_age_s: 0.0
    # our m per server position unit [0.001, 1000.0]
    action_scale_pos: 1.0
    # our rad per server rotation unit [0.001, 1000.0]
    action_scale_rot: 1.0
    # server gripper: openvla [0,1] 1 = open; closed_high [0,1] 1 = closed; signed [-1,1] +1 = closed (one of: openvla, closed_high, signed)
    gripper_convention: "openvla"
    # how a reply shorter than H is extended: repeat the last action, or still (zero motion, last gripper) (one of: repeat, still)
    segment_fill: "repeat"
    # std of the candidate noise on dx, dy, dz around a greedy server's action (m) [0.0, 0.2]
    perturb_sigma_m: 0.005
    # std of the candidate noise on droll, dpitch, dyaw (rad) [0.0, 1.0]
    perturb_sigma_rad: 0.03
    # std of the gripper noise before the majority vote [0.0, 1.0]
    perturb_sigma_gripper: 0.2
    # openvla_oft: state blocks sent as proprio, in order (ee_axisangle is derived from ee_rot6)
    proprio_blocks: "ee_pos,ee_axisangle,gripper"
    # openvla_oft: wrist image from the overhead camera (the simulated arm has no wrist camera), the wrist camera topic, or none (one of: overhead, wrist, none)
    oft_wrist_source: "overhead"
    # http: path appended to policy_url
    http_path: "/act"
    # http: request JSON whose "${name}" values are filled in; '' = instruction, state and image
    http_request_template: ""
    # http: dot path of the actions in the reply ('' = the whole reply)
    http_response_path: "actions"
    # http: arrays as nested lists (json) or json-numpy objects (one of: json, json_numpy)
    http_encoding: "json"
    # http: the reply holds one action, a chunk (N,7), or K candidates (K,N,7) (one of: action, chunk, candidates)
    http_returns: "chunk"
