# Episode life cycle and outcome, published by the episode manager (arm_driver side) at start, at
# every stage change and at the end. Transient-local so a late joiner learns the current episode.

uint8 EVENT_START = 0
uint8 EVENT_STAGE = 1
uint8 EVENT_END = 2

std_msgs/Header header          # stamp: when the event happened
uint32 episode_id               # episode
uint8 event                     # EVENT_START, EVENT_STAGE or EVENT_END
uint32 seed                     # seed of the episode (scene, disturbances)
string task                     # task name
string variant                  # ablation variant
string instruction              # the episode's instruction l
uint32 step_id                  # decision steps executed so far
string[] stage_names            # ordered stage names of the task
bool[] stages_done              # shape (len(stage_names),): stage-wise success so far
uint8 stage_index               # current stage
bool success                    # task complete
bool done                       # episode over
string termination_reason       # "", "success", "timeout", "aborted", "error: ..."
string driver_state             # arm_driver: "idle", "running", "holding: <why>"
uint32 resample_count           # resamples behind the executed segments so far
uint32 reflection_count         # guidance tokens that took effect so far (a new token in an executed segment)
string[] disturbances_fired     # "name@step" of each disturbance event so far
string run_token                # EpisodeCommand.run_token of the run this episode belongs to
