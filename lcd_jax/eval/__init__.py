"""Evaluation: PROTOCOL.md metrics (`protocol`), classic baselines (`baselines`),
the runner shared by `lcd eval`, the demo and sweeps (`runner`), and figures (`plots`)."""
