# Abstract state s_t = P(o_{1:t}, l) of the paper (Sec. III-A), published by perception_state.
# The layout (field names and blocks) travels with the first state of every episode (step 0), so a
# bag is self-describing; later states carry only layout_digest, which every consumer checks (a
# model trained on another layout refuses them). Repeating 49 names at every step cost each
# subscriber more than the state itself.

std_msgs/Header header          # stamp: time of the observation s_t was computed from; frame_id: arm base frame
uint32 episode_id               # episode this state belongs to (unique within a run)
uint32 step_id                  # decision step t within the episode, 0-based
string task                     # task name, e.g. "drawer_cycle"
string instruction              # instruction l the state was computed for (without guidance)
uint8 stage_index               # index of the current task stage, 0-based, into stage_names
string stage_name               # name of the current task stage
bool episode_done               # the episode ended with the previous step: this state is terminal, no decision follows
float32[] state                 # s_t, shape (D,); units per field: *_pos/_rel m, *_rpy/angle rad, force N, torque N m, flags 0/1
string[] field_names            # shape (D,) at step 0, else empty: name of each state field, e.g. "ee_pos.x"
string[] block_names            # at step 0, else empty: named contiguous blocks, e.g. "ee_pos", "obj0"
uint32[] block_starts           # shape (len(block_names),): first index of each block
uint32[] block_stops            # shape (len(block_names),): one past the last index of each block
string layout_digest            # StateSpec digest (sha256 prefix of names + blocks)
