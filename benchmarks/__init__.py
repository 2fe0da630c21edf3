"""The maintained benchmarks (docs/benchmarks.md), each with a smoke test, run as modules from the checkout:
`python -m benchmarks.inference`. Their shared helpers are in `benchmarks.common`; one-off studies are in
`studies/`."""
