"""Recording runs into MCAP files and reading them back; each module does one job:

* ``channels``: the message type of each recorded channel and the schemas derived from it
* ``encoding``: messages, images and times into the bytes and log times MCAP holds
* ``foxglove_scene``: the Foxglove scene and racket transform derived from the messages
* ``run_file``: one recording being written (schemas, channels, flushes, the run summary)
* ``writer``: the ``Recorder``, its queue and writer thread
* ``layout``: file names and recording ids in the recordings folder
* ``run_metadata``: the metadata a recording carries about its run (the throw index)
* ``store``: the recordings folder (listing, deletion, safe paths)
* ``recovery`` and ``salvage``: rescuing recordings cut off by a crash
* ``reader``: reading recorded messages back, validated through ``channels``
* ``errors``: the errors of all of the above
"""
