"""The solvers behind one interface (backends: SCIP, HiGHS and CP-SAT through OR-Tools' MathOpt)."""
