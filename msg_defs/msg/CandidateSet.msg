# K candidate action segments a^{(i)}_{t:t+H-1} ~ Phi(. | s_t, l') sampled by policy_sampler
# (Algorithm 2, line 3). One message per sampling attempt; attempt > 0 is a resample.

std_msgs/Header header          # stamp: when the candidates were sampled; frame_id: arm base frame (actions are in it)
uint32 episode_id               # episode the candidates were sampled for
uint32 step_id                  # decision step t
uint32 attempt                  # 0 = first sample at this step, n = n-th resample
uint32 k                        # number of candidates K
uint32 horizon                  # segment length H (actions per candidate)
uint32 action_dim               # action dimension (7: dx dy dz m, droll dpitch dyaw rad, gripper [0,1])
float32[] actions               # shape (K, H, action_dim), row-major; units as action_dim says
float32[] state                 # shape (D,): the abstract state s_t the candidates were sampled for
string instruction              # the instruction the candidates were conditioned on: l, or l (+) g
string guidance_token           # the guidance token appended to l ("" when none)
float32 temperature             # sampling temperature used (1.0 = nominal)
uint32 seed                     # seed of the sampling generator for this attempt (replayable)
string policy_backend           # which backend sampled them, e.g. "builtin", "openvla"
float32 latency_ms              # time spent sampling, ms
