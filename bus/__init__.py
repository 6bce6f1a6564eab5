"""CAN FD bus layer: catalog (wmr.dbc), codecs, NN-weight transport, bus URLs, timing/load model, logs."""
