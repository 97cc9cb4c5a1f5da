# The command to the arm: the selected segment a_best (Algorithm 2, line 9), published by
# feasibility_scorer (or a bridge) and executed by arm_driver.

std_msgs/Header header          # stamp: when the command was issued; frame_id: arm base frame
uint32 episode_id               # episode the command belongs to
uint32 step_id                  # decision step t
uint32 horizon                  # number of actions in the segment
uint32 action_dim               # 7: dx dy dz (m), droll dpitch dyaw (rad), gripper in [0, 1]
float32[] actions               # shape (horizon, action_dim), row-major, end-effector deltas in the base frame
uint32 execute_steps            # how many of the actions to execute before the next decision (1..horizon)
bool hold                       # true: hold the current position (fallback "hold"); actions are ignored
float32 energy                  # E_feas of the chosen candidate (NaN when not scored, e.g. variant base)
int32 candidate_index           # index of the chosen candidate in its CandidateSet (-1: none)
uint32 attempt                  # attempt that produced it
float32[] predicted_next_state  # shape (D,): s_hat after execute_steps actions, from F (empty when not scored)
uint32 attempts                 # sampling attempts at this step (1 = no resample)
bool feasible                   # energy <= tau_e (true when not scored)
float32 tau_e                   # feasibility threshold in force
string fallback                 # "" normal; "relax", "hold" or "policy" when no attempt was feasible
string instruction              # instruction the segment was sampled with (l or l (+) g)
string guidance_token           # guidance token in force when it was sampled ("" none)
