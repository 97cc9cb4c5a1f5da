# feasibility_scorer asks policy_sampler for another CandidateSet when min E > tau_E
# (Algorithm 2, line 6). Bounded by the scorer's max_resamples.

std_msgs/Header header          # stamp: when requested
uint32 episode_id               # episode
uint32 step_id                  # decision step t
uint32 attempt                  # the attempt number to sample next (>= 1)
float32 min_energy              # best energy of the rejected attempt
float32 tau_e                   # threshold it exceeded
string reason                   # e.g. "min_energy 3.2 > tau_E 1.1"
