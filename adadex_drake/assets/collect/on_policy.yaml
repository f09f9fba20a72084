# On-policy data for the closed loop (python -m adadex_drake.collect --config THIS): per placement, the
# learned proposer's grasp (the shipped contact-map + pose generator; `learned_weights` for others) and
# perturbations around it or around any success, so the classifier sees the grasps it judges at run time
# and a failed learned grasp gets nearby successes to pair with (the adapter's rescue targets).
attempts_per_shard: 10
heuristic_per_shard: 0
synthesis_per_shard: 0
learned_per_shard: 1
