# A corrective guidance token g = R(s_t, a_best, delta_t, l) (Sec. III-B), published by reflector
# when ||delta_t|| > tau_delta. policy_sampler appends it to the instruction (l' = l (+) g) and
# applies the temporary sampling adjustments below.

std_msgs/Header header          # stamp: when the guidance was generated
uint32 episode_id               # episode
uint32 step_id                  # the decision step whose transition triggered it
string token                    # vocabulary token, e.g. "reduce_force" (see physreflect_ros.core.guidance)
uint16 token_id                 # index of token in the vocabulary
string text                     # natural-language form appended to the instruction
string source                   # "reflector", "physics_teacher", "llm_teacher", "rule"
float32[] delta                 # shape (D,): the discrepancy s_{t+1} - s_hat_{t+1} that triggered it
float32 delta_norm              # ||delta|| in normalized state units
float32 tau_delta               # tolerance it exceeded
float32 confidence              # reflector confidence in [0, 1]
float32 temperature_scale       # multiply the sampling temperature by this (1.0 = unchanged)
uint32 k_override               # candidate count to use while active (0 = unchanged)
uint32 horizon_override         # segment length to use while active (0 = unchanged)
uint32 active_steps             # decision steps the adjustments last (0 = until the next success/stage change)
