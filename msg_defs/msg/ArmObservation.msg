# One observation o_t of the arm and the scene, published by arm_driver after every executed step
# (and after a reset). perception_state turns the history of these into s_t = P(o_{1:t}, l).
# Values are float64 so the state computed in the graph equals the one computed in-process.

std_msgs/Header header          # stamp: observation time; frame_id: arm base frame
uint32 episode_id               # episode
uint32 step_id                  # control steps executed so far in the episode (0 = just reset)
int32 decision_step             # decision step t this observation starts; -1 inside a multi-action segment
bool episode_done               # the episode ended with the step that led here: no decision follows
string task                     # task name
string instruction              # the episode's language instruction l (from the task's templates)
float64 sim_time                # simulator time, s (robot clock on hardware)
float64[] qpos                  # shape (7,): joint positions, rad
float64[] qvel                  # shape (7,): joint velocities, rad/s
float64[] tcp_pos               # shape (3,): tool centre point position, m, base frame
float64[] tcp_mat               # shape (9,): tool rotation matrix, row-major, base frame
float64 gripper_opening         # distance between the finger pads, m (0 .. 0.08)
float64 gripper_command         # last gripper command, 0 = open .. 1 = closed
float64[] wrench                # shape (6,): wrist force N (base frame), torque N m (sensor frame), tared
float64[] objects               # shape (N, 3) row-major: tracked object positions, m, base frame (0 where absent)
float64[] goals                 # shape (N, 3) row-major: goal position of each object slot, m, base frame
float64[] present               # shape (N,): 1 when object slot k is tracked, else 0
float64 articulation            # normalized articulation (drawer opening, lid angle, press depth) in [0, 1]
bool articulation_present       # the task has an articulation
uint32 stage                    # stages completed so far
uint32 n_stages                 # number of stages of the task
