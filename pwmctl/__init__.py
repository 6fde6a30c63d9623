"""pwmctl: design, simulate and tune the controller of a PWM flow-control valve (Omara 1992)."""
