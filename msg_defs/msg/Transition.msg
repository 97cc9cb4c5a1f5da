# One executed decision step (s_t, a, s_{t+1}) with the feasibility prediction and the reflection
# outcome: the record the failure dataset D_fail and the Phase I datasets are built from.
# Written to every bag, once per executed step.

std_msgs/Header header          # stamp: when s_{t+1} was observed; frame_id: arm base frame
uint32 episode_id               # episode
uint32 step_id                  # decision step t
string task                     # task name
string variant                  # ablation variant the step ran under
string source                   # who acted: "policy", "expert", "noisy_expert"
float32[] s_t                   # shape (D,): abstract state before the step
uint32 execute_steps            # number of actions executed in this step (n)
uint32 action_dim               # 7
float32[] actions               # shape (n, action_dim): the actions actually sent (after clamping)
float32[] commanded_actions     # shape (n, action_dim): the actions as selected, before the driver clamped them
float32[] s_next                # shape (D,): observed abstract state s_{t+1}
float32[] s_hat_next            # shape (D,): F's prediction for s_{t+1} (empty when not scored)
float32[] delta                 # shape (D,): s_{t+1} - s_hat_{t+1} (empty when not scored)
float32 delta_norm              # ||delta|| in normalized state units (NaN when not scored)
float32 tau_delta               # discrepancy tolerance in force
float32 energy                  # E_feas of the executed segment (NaN when not scored)
float32 tau_e                   # feasibility threshold in force
bool feasible                   # energy <= tau_e
uint32 attempts                 # sampling attempts at this step (1 = no resample)
bool discrepancy                # delta_norm > tau_delta
bool reflection_triggered       # a Guidance was issued after this step
string new_guidance_token       # the token issued after this step ("" none): in force from the next step
string instruction              # instruction in force when the segment was sampled (l or l (+) g)
string guidance_token           # guidance token in force when sampled ("" none)
uint8 stage_index               # stage after the step
string stage_name               # stage name after the step
bool stage_advanced             # the step completed a stage
bool success                    # the task is complete after the step
bool done                       # the episode ended with this step
bool clamped                    # the driver clamped at least one action (limits)
string[] diagnostic_names       # names of the privileged simulator diagnostics (empty on a real robot)
float32[] diagnostics           # shape (len(diagnostic_names),): contact force N, misalignment m, slip m/s ...
float64[] sim_state             # full simulator state before the step (empty on a real robot): replay from here
string layout_digest            # StateSpec digest of s_t/s_next
