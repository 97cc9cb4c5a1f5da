# Every committed model and result, and how it is made: `physreflect reproduce` runs these stages in
# order, skipping each one whose command, parameter files (parsed content) and inputs (content
# hashes) are what params/pipeline.lock.json recorded. `physreflect reproduce --dry-run` says which
# stages are stale and why. Code: physreflect_ros/pipeline/. docs/training.md explains the recipe.
#
# deps: what a stage reads; params: parameter files that are part of its identity; outs: what it
# writes that is committed; local: what it writes that is not (data/, bags/: rebuilt on demand).
version: 1
# never hashed inside an output folder: per-episode logs (not committed) and resume state
ignore: [episodes.jsonl, train_state.pt, "*.logs"]
stages:
  # Phase I data (Algorithm 1, D_hq and D_mix): expert, noisy expert and DART episodes of the five tasks
  - name: collect_hq
    about: 400 expert episodes (D_hq)
    cmd: physreflect collect --task all --kind hq --episodes 80 --seed 0 --out data/hq6
    local: [data/hq6]
  - name: collect_mix
    about: 200 expert + 400 noisy-expert episodes (D_mix)
    cmd: >-
      physreflect collect --task all --kind mix --episodes 120 --seed 0
      --max-steps drawer_cycle=220,lid_open=240,table_busy=150,shelf_insert=160,part_assembly=160 --out data/mix6
    local: [data/mix6]
  - name: collect_dart
    about: 600 DART episodes, the successful ones kept
    cmd: >-
      physreflect collect --task all --kind dart --episodes 120 --seed 0 --dart-scale 0.5
      --max-steps drawer_cycle=220,lid_open=240,table_busy=150,shelf_insert=160,part_assembly=160 --out data/dart6
    local: [data/dart6]
  # Phase I (stages a-c): policy, F and G; the -CT ablation trains F and G without L_cyc
  - name: phase1_full
    cmd: >-
      physreflect train phase1 --config params/train.yaml --mix data/mix6 --hq data/hq6 --dart data/dart6
      --out data/phase1/full --threads 1
    deps: [data/mix6, data/hq6, data/dart6]
    params: [params/train.yaml]
    local: [data/phase1/full]
  - name: phase1_ct
    cmd: >-
      physreflect train phase1 --config params/train.yaml --mix data/mix6 --hq data/hq6 --dart data/dart6
      --out data/phase1/ct --ct --threads 1
    deps: [data/mix6, data/hq6, data/dart6]
    params: [params/train.yaml]
    local: [data/phase1/ct]
  - name: candidate_set
    about: the policy's candidates at held-out expert states, each simulated and labelled (train eval --candidates)
    cmd: physreflect train candidate-set --model data/phase1/full --hq data/hq6 --out models/candidate_set.npz
    deps: [data/phase1/full/checkpoint.pt, data/hq6]
    outs: [models/candidate_set.npz]
  # tau_E and tau_delta fitted to the policy's own closed-loop episodes (development seeds)
  - name: calibrate_policy
    cmd: physreflect train calibrate-policy --models data/phase1 --seeds 555,557 --episodes 20 --out models
    deps: [data/phase1/full, data/phase1/ct]
    outs: [models/full, models/ct]
  # Phase II: failures of the feasibility loop, replayed into D_fail, corrections searched, reflector trained
  - name: collect_failures_none
    cmd: >-
      physreflect collect-failures --task all --episodes 10 --disturb none --seed 0 --models models
      --out bags/failures/none
    deps: [models/full/checkpoint.pt]
    local: [bags/failures/none]
  - name: collect_failures_push
    cmd: >-
      physreflect collect-failures --task all --episodes 10 --disturb push --seed 1 --models models
      --out bags/failures/push
    deps: [models/full/checkpoint.pt]
    local: [bags/failures/push]
  - name: replay_failures
    cmd: physreflect replay bags/failures --flagged --out data/d_fail
    deps: [bags/failures/none, bags/failures/push]
    local: [data/d_fail]
  - name: phase2
    cmd: physreflect train phase2 --d-fail data/d_fail --models models --out models/reflector --corrections 300
    deps: [data/d_fail, models/full/checkpoint.pt]
    outs: [models/reflector]
  # the reports (report seeds: each set of choices is run on them once)
  - name: eval_main
    about: 3000 paired episodes, five tasks x five variants + the scripted expert (the README's table)
    cmd: >-
      physreflect eval --tasks all --variants all --episodes 20 --seeds 2026,2027,2028,2029,2030
      --workers 2 --out results/main
    deps: [models/full/checkpoint.pt, models/ct/checkpoint.pt]
    params: [params/feasibility_scorer.yaml, params/policy_sampler.yaml, params/reflector.yaml]
    outs: [results/main]
  - name: eval_push
    about: the same under external pushes
    cmd: >-
      physreflect eval --tasks all --variants all --episodes 20 --seeds 3001,3002,3003,3004,3005
      --disturb push --workers 2 --out results/disturb_push
    deps: [models/full/checkpoint.pt, models/ct/checkpoint.pt]
    params: [params/feasibility_scorer.yaml, params/policy_sampler.yaml, params/reflector.yaml]
    outs: [results/disturb_push]
