# Request to the episode manager: start (reset) an episode with a seed, or stop the current one.

uint8 COMMAND_START = 0
uint8 COMMAND_STOP = 1

std_msgs/Header header          # stamp: when the command was issued
uint8 command                   # COMMAND_START or COMMAND_STOP
uint32 episode_id               # episode to start or stop
uint32 seed                     # seed for the scene and disturbance schedule (START)
string task                     # task name ("" = the driver's configured task)
string disturbances             # disturbance level or spec ("" = none)
uint32 max_steps                # decision step limit (0 = the task's default)
string run_token                # the client's id for this run: the driver's statuses of its episodes carry it,
                                # and only it may stop them ("" = anonymous, e.g. ros2 topic pub)
bool preempt                    # START while another run's episode runs: end that one first (else refused)
