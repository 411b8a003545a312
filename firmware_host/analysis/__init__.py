"""What is computed from run logs (read by :func:`bellowpair.firmware_host.runlog.read_log`).

- :mod:`.segments` -- setpoint segments and the error statistics of Section IV-B;
- :mod:`.fig4` -- the paper's Fig. 4 panels of a run;
- :mod:`.openloop_table` -- the open-loop table built from a calibration sweep's log;
- :mod:`.experiments` -- Fig. 5a, 5b and 6 on the emulated rig (the plan and the runs);
- :mod:`.summary`, :mod:`.figures` -- the experiments' summary next to the paper's numbers,
  and their figures;
- :mod:`.common_mode` -- the pressures' common mode of a run and its drift;
- :mod:`.sampled_check` -- the sampled-loop prediction against the emulated rig;
- :mod:`.pool` -- independent runs in this process or on a process pool.
"""
