"""Command lines that wire several packages together (they may import every layer below them).

fp-train lives here because its in-training rollouts run the policy being trained in the simulator:
policy/ holds the training command itself and knows no simulator.
"""
