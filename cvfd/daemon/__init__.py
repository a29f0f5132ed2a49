"""The cvfd workstation daemon: persistent store, task state machine and messaging."""
