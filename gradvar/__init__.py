"""gradvar: how good are the policy-gradient estimates of actor-critic agents in POMDPs when
the critic sees the history only (HOPG) or also the hidden state (SHPG)?

Subpackages: :mod:`gradvar.measure` (the measurement), :mod:`gradvar.sweep` (grids of runs),
:mod:`gradvar.report` (results, studies, the HTML report); :mod:`gradvar.cli` is the command line.
"""
