"""One module per CLI command: `add_parser(sub)`, `run(args) -> int`, and
optionally `demo_step(out_dir, ctx) -> dict` used by `valvejax demo`."""
