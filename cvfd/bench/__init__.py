"""The paper's experiment at scale (``cvfd bench``): trials of cvfd and its baselines
on the simulated workstation, the judge's verdicts, the report."""

from cvfd.bench.panel_family import PanelFamily, random_panels
from cvfd.bench.paper import BenchConfig, Experiment

__all__ = ["BenchConfig", "Experiment", "PanelFamily", "random_panels"]
