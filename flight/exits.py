"""The commands' exit statuses, in one place so that each means one thing to a user's
script whichever command returns it (README, "The commands").

EXIT_PARTIAL      a flight whose results are whole but whose rerun recording failed, an
                  experiment some of whose runs failed after their retries, or a campaign
                  a lost worker stopped (what finished is saved; `--resume` goes on);
EXIT_USAGE        bad input: one line `bopomdp: error: ...`, nothing run;
EXIT_SAFE_STOP    stopped safely: a flight's failsafe (link lost, too low, geofence, a full,
                  read-only or failing disk), or an experiment or campaign such a disk
                  stopped; what finished is saved and `--resume` goes on once the cause is
                  gone;
EXIT_INTERRUPTED  Ctrl-C (128 + SIGINT, what a shell reports for one); SIGTERM and SIGHUP
                  end a command the same way with 128 + their number, 143 and 129
                  (flight.interrupt.Terminated.status).
"""

EXIT_PARTIAL = 1
EXIT_USAGE = 2
EXIT_SAFE_STOP = 3
EXIT_INTERRUPTED = 130
