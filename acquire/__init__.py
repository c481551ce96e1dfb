"""acquire: the simulated ADC front end (cantilever + gauge chain + ADC) of one sensor."""
