"""What long runs (evaluations, training, collection) stand on: append-only JSON lines that survive a kill
(`jsonl`), and process hygiene (`processes`: children die with their parent, one writer per folder)."""
