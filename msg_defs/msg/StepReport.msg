# What arm_driver did with one ActionSegment: the actions actually applied (after clamping), the
# task outcome and, in simulation, privileged diagnostics and the simulator state before the step
# (so any recorded step can be replayed). The reflector joins it into the Transition record.

std_msgs/Header header          # stamp: when execution finished; frame_id: arm base frame
uint32 episode_id               # episode
uint32 step_id                  # decision step t the segment was commanded for
uint32 execute_steps            # actions executed (n)
uint32 action_dim               # 7
float32[] commanded_actions     # shape (n, action_dim): as received
float32[] applied_actions       # shape (n, action_dim): as applied after clamping to limits
bool clamped                    # at least one action was clamped
string[] clamp_reasons          # why, e.g. "workspace z", "joint 4 limit", "velocity"
bool held                       # the driver held position instead (hold command, watchdog or rejected command)
string rejected_reason          # non-empty when the command was rejected (NaN, wrong size, unknown episode)
uint8 stage_index               # stages completed after the step
string stage_name               # current stage after the step ("done" when all completed)
bool stage_advanced             # a stage was completed during the step
bool[] stages_done              # stage-wise success after the step
bool success                    # the task is complete
bool done                       # the episode ended
bool failed                     # the task detected an unrecoverable failure (object knocked off ...)
string[] events                 # disturbance and stage events during the step, "kind:detail@step"
string[] diagnostic_names       # names of the privileged diagnostics (empty on a real robot)
float32[] diagnostics           # shape (len(diagnostic_names),): contact force N, penetration m, slip m/s ...
float64[] sim_state_before      # simulator state before the step (empty on a real robot)
