//! Reference imagination through the RSSM's own burn forward (filled in with the model modules).
