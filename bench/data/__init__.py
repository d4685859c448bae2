"""The data layer: the real dataset layout, its checks, and the built-in synthetic dataset.

`bench.data.layout` reads the `[object]_[degree]_[illumination]/N.jpg + test.txt` layout
(docs/architecture.md "Data"); `bench.data.synth` writes that layout from a physical simulation.
"""
