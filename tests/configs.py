"""Small configurations that several test files run the `prex` commands on."""

#: Two UTs of the default preset: the smallest array with a baseline (one per run).
TWO_UTS_TOML = """base = "vlti_gravity"

[[array.telescopes]]
name = "U1"
x_m = -9.925
y_m = -20.335

[[array.telescopes]]
name = "U2"
x_m = 14.887
y_m = 30.502
"""
