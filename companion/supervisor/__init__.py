"""The supervisor: an explicit state machine that decides what the companion does next."""
