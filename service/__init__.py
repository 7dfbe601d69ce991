"""HTTP pose service: FastAPI app, engine (batching, hot reload), metrics, settings and client.

python -m service --host 127.0.0.1 --port 8000       # serves lmo@production from the default store
"""

__version__ = "0.1.0"
