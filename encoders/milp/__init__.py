"""The mixed-integer linear program: the sparse model built block by block (model), linear
expressions as arrays (linarray), and the reduction of a quantised MILP to a pure integer
program for CP-SAT (integerize).
"""
