"""jaxgrasp.experiments: the project's experiments as library code, thin scripts on top.

table1          the paper's Table I in simulation: a frozen config with presets, the
                perception step of a trial, the methods and their ranking, the executions
table1_report   Table I's summary, markdown, CSV and bar chart
stats           Wilson intervals, bootstrap and paired bootstrap over trials
completion_eval completion on held-out objects: baselines, the network, MC calibration
sim_sweep       the grasps and settled placements of the simulation benchmarks
gpd_reference   GPD's own recorded runs: clouds, hand, candidates, and the overlap metric
synthetic       the grasp stage's synthetic inputs: a cloud with a completion-like std, random
                grasps
"""
