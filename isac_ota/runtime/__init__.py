"""The process runtime every role shares: the Zenoh bus (``bus``), the process loop (``loop``), role
options, scenario, warm-up and final DIAG (``role``), scenario flags (``scenario_args``) and the
platform's stall probe (``platform_probe``).  Depends on nothing above the shared package."""
