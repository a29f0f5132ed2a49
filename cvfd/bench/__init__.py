"""The paper's experiment at scale (``cvfd bench``): trials of cvfd and its baselines
on the simulated workstation, the judge's verdicts, the report."""
