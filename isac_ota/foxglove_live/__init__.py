"""The live view: a run's frames from Zenoh, as Foxglove channels on a Foxglove WebSocket server
(``isac-ota foxglove-live``; ``isac-ota run --foxglove-live [PORT]`` starts it)."""
