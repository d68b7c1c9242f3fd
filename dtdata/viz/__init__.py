"""Showing dtdata in rerun: episodes as columns of time series and 3D paths, scene renders, training curves.

`episodes` turns store rows into `EpisodeView`s (plain numpy, no rerun); `blueprint` lays them out; `log`
sends them with rerun's columnar API; `sink` opens the recording (file, spawned viewer or web server);
`render` replays states into frames. rerun, robosuite and MuJoCo are imported inside functions only.
"""
