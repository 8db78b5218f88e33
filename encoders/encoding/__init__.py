"""The encodings: a planning problem (problem) becomes a MILP. The shared part (context: states,
inputs, dynamics, cost, workspace), the truth known before solving (static_truth, reachability),
the temporal encodings (polarity, the default; paper, the seed paper's reference), inter-sample
safety (safety), and the apply/invert pair (encoder).
"""
