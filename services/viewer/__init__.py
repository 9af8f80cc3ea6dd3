"""Live viewer: the pipeline's wire as a Foxglove scene (WebSocket), raw MCAP recording and replay."""
