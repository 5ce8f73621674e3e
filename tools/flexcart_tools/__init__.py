"""flexcart tools: the design workbench, launcher, recorder and bag analysis.

The analysis modules are plain numpy/scipy/python-control and import no ROS.
"""
