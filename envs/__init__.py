"""The simulators: scenes and banks (`scenes`), the search environment (`search`, §4), the
retrieval environment (`retrieval`, §5) and viewers of their states (`viewer`)."""
