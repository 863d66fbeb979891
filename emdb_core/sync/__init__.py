"""Clock synchronisation of the EM and phone streams (hand clap) and resampling to video frames."""
