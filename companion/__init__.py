"""IBVS companion: robust NMPC visual servoing for MAVLink quadrotors."""
