"""The task-structure lower bound and the proofs built on it, lowest module first: the HiGHS block
LPs (block_lp), the obstacle-free task relaxation and its LP over a box of dwell starts
(relaxation), branching one box (expansion), the worker processes that expand boxes beside the
search (workers), the mirror symmetry that halves it (symmetry), the resumable best-first
branch and bound (search), and the decomposition that proves a plan optimal with the bound or
adds it as a cut (decomposition)."""
