"""What each `bopomdp` subcommand does, given its parsed flags (flight.cli parses them).

fly         one mapping mission into a run folder
experiment  the paper's comparisons, sweeps, Figure compTraj
compare     one run's planner against another's, trial by trial
faults      the fault campaign
sitl        the twin as a MAVLink vehicle
view        open (or list) a run's recordings
"""
