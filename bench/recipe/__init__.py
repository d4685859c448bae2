"""The recipe: everything a run's numbers depend on besides the data and the network.

The configuration and its profiles (`config`), the CPU kernels (`kernels`), device,
precision and memory format (`runtime`), the data prepared for a run (`prepare`), the
training loop (`train`), the metrics (`evaluate`), timing (`timing`), the distributed split
of a batch (`distributed`) and where derived files live (`paths`); the profiles in words
(`profiles_text`, presentation). docs/architecture.md, "The layers".
"""
