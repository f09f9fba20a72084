# On-policy data for the closed loop behind the decoded first grasp (python -m adadex_drake.collect --config
# THIS): per placement, the deployed first grasp (`planning.map_grasp` with its defaults, as the
# no-adaptation and adadexgrasp methods build it) and perturbations around it or around any success, so the
# classifier learns to judge the grasps it sees at run time and a failed first grasp gets nearby successes
# to pair with (the adapter's rescue targets).
attempts_per_shard: 10
heuristic_per_shard: 0
synthesis_per_shard: 0
learned_per_shard: 1
learned_decoded: true
