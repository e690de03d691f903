"""The application around the library: the command line, figures and browser playback."""
