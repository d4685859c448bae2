"""The paper's own network: TDL, time-sensitive dual-resolution learning (Sec. 3.2-3.3).

`tdl.network` holds the builder `create_tdl` and the registered variants `tdl_full` and
`tdl_simplified`; the Table 5 single-pathway ablations are `create_tdl(pathways=...)`.
Build models through `bench.registry.create_model`, which imports this package lazily.
"""
