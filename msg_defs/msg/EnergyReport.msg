# Consistency energies E^{(i)} = E_feas(s_t, a^{(i)}) of one CandidateSet (eq. 5) and the selection
# of Algorithm 2 (lines 4-8), published by feasibility_scorer.

std_msgs/Header header          # stamp: when scoring finished; frame_id: arm base frame
uint32 episode_id               # episode of the scored CandidateSet
uint32 step_id                  # decision step t
uint32 attempt                  # attempt number of the scored CandidateSet
uint32 k                        # number of candidates scored
uint32 horizon                  # segment length H
uint32 state_dim                # D, length of the abstract state
float32[] energies              # shape (K,): E_feas per candidate, in normalized action units squared
int32 chosen_index              # argmin_i E^{(i)}; -1 when nothing was chosen (resample requested)
float32 min_energy              # E^{(i*)}
float32 tau_e                   # feasibility threshold tau_E in force for this decision
bool feasible                   # min_energy <= tau_e
bool resample_requested         # true: the scorer asked policy_sampler for another attempt
string fallback                 # "" normal; "relax": best over attempts accepted above tau_E; "hold": hold position; "policy": the policy's own first candidate
float32[] predicted_states      # shape (K, H, D) or (1, H, D) of the chosen one (see predicted_count): s_hat_{t+1..t+H}
uint32 predicted_count          # how many candidates predicted_states covers (K, or 1 = chosen only)
string variant                  # ablation variant: base, no_reflection, no_feasibility, no_cycle_training, full
float32 latency_ms              # time spent scoring, ms
