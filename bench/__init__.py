"""Benchmarks and rigs of the project (not shipped: the wheel and the image leave them out).

Each benchmark is a script, ``python -m bench.<name> --help``, that prints its figures and
writes them as JSON (docs/BENCHMARKS.md has the current ones and how each is measured); the
rigs (a fleet in network namespaces, a chaos run, the gateway's fuzzing, screenshots) run the
same way, and the tests use them too. Nothing of the product imports this package.
"""
