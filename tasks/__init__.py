"""Luigi tasks, one module per stage; each run() calls one nacr_core function."""
