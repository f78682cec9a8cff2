"""The web server: FastAPI app factory, teach websocket, realtime session loop, viser view."""
