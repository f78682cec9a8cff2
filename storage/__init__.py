"""Session log storage: SQLAlchemy 2 models, engine setup (SQLite WAL), batched writer."""
