"""Evaluation (§8, §9): paired search evaluation (`evaluate`), the retrieval evaluation
(`retrieval`), the report and its figures (`report`) and the paper's numbers (`paper`)."""
