"""Online identification (thesis ch. III): the frequency-response identifier of eqs. 3.5, 3.21-3.24."""
