"""The lab session: one run of a protocol into one directory (journal, resume, operator prompts, the devices it
builds, its plan, and clean interruption)."""
