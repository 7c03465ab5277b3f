"""MuJoCo simulation of the paper's imitation task (Section III.A): scene, primitives, ERS test data."""
