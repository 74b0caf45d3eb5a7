"""The database index: its interface, building in resumable shards, search, HNSW/faiss backends, Ray."""
