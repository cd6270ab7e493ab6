"""The backend-neutral scene: world types, lane graph, candidate routes, the scene state
and its spaces, outcomes and reward, raster frames. Imports no simulator and no backend."""
