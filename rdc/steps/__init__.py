"""Pipeline steps, one module each. A step never imports another step."""

ALL_STEPS: list = []
