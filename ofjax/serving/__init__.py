"""The VLM service: queries, backends behind one interface, a batching queue and a disk cache."""
