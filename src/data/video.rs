//! Video decoding and encoding with FFmpeg (ffmpeg-next).
//!
//! `VideoReader` returns the frame shown at each requested timestamp (the
//! last frame whose presentation time is at or before it), after seeking to
//! the keyframe before the first one, and again whenever the next wanted
//! frame's keyframe lies past the decoded position, so sparse frames of a
//! clip cost their GOPs' leading frames, not the whole clip. `VideoWriter`
//! writes H.264 MP4 with a chosen keyframe interval, which is what makes
//! clip random access cheap.

use std::path::{Path, PathBuf};
use std::sync::Once;

use anyhow::{anyhow, bail, Context, Result};
use ffmpeg_next as ffmpeg;
use ffmpeg::format::Pixel;
use ffmpeg::software::scaling;
use image::RgbImage;

/// Initialises FFmpeg once per process and silences its console logging
/// (errors reach the caller as `Result`s instead).
pub fn init() {
    static INIT: Once = Once::new();
    INIT.call_once(|| {
        ffmpeg::init().expect("FFmpeg failed to initialise");
        ffmpeg::log::set_level(ffmpeg::log::Level::Fatal);
    });
}

/// What the container says about its video stream.
#[derive(Clone, Debug, PartialEq)]
pub struct VideoInfo {
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    pub duration_sec: f64,
    /// Frame count from the container (0 when the container does not say).
    pub frames: u64,
}

/// Output size of decoded frames.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FrameSize {
    Native,
    /// Scale so the shorter side has this many pixels (both sides even).
    ShortSide(u32),
    Exact(u32, u32),
}

impl FrameSize {
    pub fn resolve(self, width: u32, height: u32) -> (u32, u32) {
        let even = |v: f64| ((v / 2.0).round() as u32).max(1) * 2;
        match self {
            FrameSize::Native => (width, height),
            FrameSize::Exact(w, h) => (w, h),
            FrameSize::ShortSide(s) => {
                let scale = s as f64 / width.min(height) as f64;
                (even(width as f64 * scale), even(height as f64 * scale))
            }
        }
    }
}

pub struct VideoReader {
    path: PathBuf,
    input: ffmpeg::format::context::Input,
    stream_index: usize,
    time_base: f64,
    start_time: f64,
    decoder: ffmpeg::decoder::Video,
    info: VideoInfo,
    decoded: u64,
}

impl VideoReader {
    /// Opens a video file. `threads` is the codec's thread count: keep it at 1
    /// when rayon already runs one video per core.
    pub fn open(path: &Path, threads: usize) -> Result<Self> {
        init();
        let input = open_input(path).with_context(|| format!("cannot open video {}", path.display()))?;
        let stream = input
            .streams()
            .best(ffmpeg::media::Type::Video)
            .ok_or_else(|| anyhow!("{} has no video stream", path.display()))?;
        let stream_index = stream.index();
        let tb = stream.time_base();
        let time_base = tb.numerator() as f64 / tb.denominator().max(1) as f64;
        let start_time = if stream.start_time() == ffmpeg::ffi::AV_NOPTS_VALUE {
            0.0
        } else {
            stream.start_time() as f64 * time_base
        };
        let rate = stream.avg_frame_rate();
        let fps = if rate.denominator() != 0 && rate.numerator() > 0 {
            rate.numerator() as f64 / rate.denominator() as f64
        } else {
            0.0
        };
        let duration_sec = if stream.duration() > 0 {
            stream.duration() as f64 * time_base
        } else {
            input.duration().max(0) as f64 / ffmpeg::ffi::AV_TIME_BASE as f64
        };
        let frames = stream.frames().max(0) as u64;
        let mut context = ffmpeg::codec::context::Context::from_parameters(stream.parameters())
            .with_context(|| format!("{}: unsupported codec parameters", path.display()))?;
        context.set_threading(ffmpeg::codec::threading::Config::count(threads.max(1)));
        let decoder = context
            .decoder()
            .video()
            .with_context(|| format!("{}: cannot open video decoder", path.display()))?;
        let info = VideoInfo { width: decoder.width(), height: decoder.height(), fps, duration_sec, frames };
        if info.width == 0 || info.height == 0 {
            bail!("{}: video stream has zero size", path.display());
        }
        Ok(Self { path: path.to_owned(), input, stream_index, time_base, start_time, decoder, info, decoded: 0 })
    }

    pub fn info(&self) -> &VideoInfo {
        &self.info
    }

    /// Frames the decoder has produced since `open` (wanted or not).
    pub fn decoded_frames(&self) -> u64 {
        self.decoded
    }

    /// Decodes the frame on screen at each timestamp (seconds from the start
    /// of the video, ascending). Times before the first frame give the first
    /// frame; times past the end give the last one.
    pub fn frames_at(&mut self, times: &[f64], size: FrameSize) -> Result<Vec<RgbImage>> {
        if times.is_empty() {
            return Ok(Vec::new());
        }
        if times.windows(2).any(|w| w[1] < w[0]) {
            bail!("frames_at needs ascending timestamps");
        }
        // Some files (no packet durations, odd edit lists) seek past their
        // last keyframe near the end; decoding from the start then still works.
        match self.decode_from(times[0], times, size) {
            Err(_) if times[0] > 0.0 => self.decode_from(0.0, times, size),
            result => result,
        }
    }

    fn decode_from(&mut self, seek_to: f64, times: &[f64], size: FrameSize) -> Result<Vec<RgbImage>> {
        let (out_w, out_h) = size.resolve(self.info.width, self.info.height);
        // A frame counts as "at" t when its pts is within a quarter frame of t.
        let slack = if self.info.fps > 0.0 { 0.25 / self.info.fps } else { 1e-3 };
        self.seek(seek_to)?;

        let mut scaler: Option<scaling::Context> = None;
        let mut to_rgb = |frame: &ffmpeg::frame::Video| -> Result<RgbImage> {
            let sc = match &mut scaler {
                Some(sc) => sc,
                None => scaler.insert(scaling::Context::get(
                    frame.format(), frame.width(), frame.height(),
                    Pixel::RGB24, out_w, out_h, scaling::Flags::AREA,
                )?),
            };
            let mut rgb = ffmpeg::frame::Video::empty();
            sc.run(frame, &mut rgb)?;
            Ok(rgb_frame_to_image(&rgb))
        };

        let mut out = Vec::with_capacity(times.len());
        let mut held: Option<ffmpeg::frame::Video> = None;
        let mut decoded = ffmpeg::frame::Video::empty();
        let mut packets_done = false;
        // The wanted frame a seek was last made for: at most one seek each.
        // The index keeps decode times, which with B-frames run behind the
        // display times the seek is asked for, and a seek can land on an
        // earlier keyframe than the lookup names: without the limit a B-frame
        // MP4 was sought to the same place forever.
        let mut sought_for = None;
        while out.len() < times.len() {
            // Jump ahead when the next wanted frame's keyframe lies past what
            // is decoded: the frames in between are never shown.
            let next = times[out.len()];
            if let Some(held_time) = held.as_ref().map(|f| self.frame_time(f)) {
                if sought_for != Some(out.len()) && self.keyframe_at_or_before(next).is_some_and(|k| k > held_time + slack) {
                    self.seek(next)?;
                    sought_for = Some(out.len());
                    held = None;
                    packets_done = false;
                }
            }
            if !self.receive(&mut decoded)? {
                if packets_done {
                    break;
                }
                packets_done = !self.feed_packet()?;
                continue;
            }
            let t = self.frame_time(&decoded);
            while out.len() < times.len() && times[out.len()] + slack < t {
                let frame = held.as_ref().unwrap_or(&decoded);
                out.push(to_rgb(frame)?);
            }
            // A frame within a quarter frame of the wanted time is the frame
            // at that time: no need to decode the next one to know.
            while out.len() < times.len() && (times[out.len()] - t).abs() <= slack {
                out.push(to_rgb(&decoded)?);
            }
            // Keep the decoder's reference-counted buffer; no pixel copy.
            held = Some(std::mem::replace(&mut decoded, ffmpeg::frame::Video::empty()));
        }
        let last = held.ok_or_else(|| anyhow!("{}: no frame could be decoded", self.path.display()))?;
        while out.len() < times.len() {
            out.push(to_rgb(&last)?);
        }
        Ok(out)
    }

    fn seek(&mut self, t: f64) -> Result<()> {
        let ts = ((t + self.start_time) * ffmpeg::ffi::AV_TIME_BASE as f64) as i64;
        self.input
            .seek(ts, ..ts.max(0) + 1)
            .or_else(|_| self.input.seek(0, ..1))
            .with_context(|| format!("{}: seek to {t:.3}s failed", self.path.display()))?;
        self.decoder.flush();
        Ok(())
    }

    /// Presentation time of the last keyframe at or before `t`, from the
    /// container's index (None where the container keeps no index).
    fn keyframe_at_or_before(&self, t: f64) -> Option<f64> {
        let stream = self.input.stream(self.stream_index)?;
        let ts = ((t + self.start_time) / self.time_base).round() as i64;
        // SAFETY: the stream pointer lives as long as `self.input`; the entry
        // is only read before the next call into the demuxer.
        let entry = unsafe {
            ffmpeg::ffi::avformat_index_get_entry_from_timestamp(
                stream.as_ptr() as *mut _,
                ts,
                ffmpeg::ffi::AVSEEK_FLAG_BACKWARD,
            )
        };
        // SAFETY: non-null entries point into the stream's index.
        let entry = unsafe { entry.as_ref() }?;
        Some(entry.timestamp as f64 * self.time_base - self.start_time)
    }

    /// Sends the next packet of the video stream to the decoder; false at EOF.
    fn feed_packet(&mut self) -> Result<bool> {
        for (stream, packet) in self.input.packets() {
            if stream.index() != self.stream_index {
                continue;
            }
            // A damaged packet is not fatal: the decoder may recover at the next keyframe.
            let _ = self.decoder.send_packet(&packet);
            return Ok(true);
        }
        self.decoder.send_eof().ok();
        Ok(false)
    }

    fn receive(&mut self, frame: &mut ffmpeg::frame::Video) -> Result<bool> {
        match self.decoder.receive_frame(frame) {
            Ok(()) => {
                self.decoded += 1;
                Ok(true)
            }
            Err(ffmpeg::Error::Other { errno }) if errno == ffmpeg::ffi::EAGAIN => Ok(false),
            Err(ffmpeg::Error::Eof) => Ok(false),
            Err(e) => Err(anyhow!("{}: decode error: {e}", self.path.display())),
        }
    }

    fn frame_time(&self, frame: &ffmpeg::frame::Video) -> f64 {
        let pts = frame.timestamp().or(frame.pts()).unwrap_or(0);
        pts as f64 * self.time_base - self.start_time
    }
}

/// Opens a container. Probing the streams (which decodes frames) is skipped
/// when the header already gives the video stream's size, frame rate and
/// decoder configuration, as an MP4's does (the pixel format then comes
/// with the first decoded frame).
fn open_input(path: &Path) -> Result<ffmpeg::format::context::Input> {
    use std::os::unix::ffi::OsStrExt;
    let c_path = std::ffi::CString::new(path.as_os_str().as_bytes())?;
    let mut ctx = std::ptr::null_mut();
    // SAFETY: FFmpeg's open/probe/close protocol on a context pointer we own until `wrap` takes it.
    unsafe {
        let opened = ffmpeg::ffi::avformat_open_input(&mut ctx, c_path.as_ptr(), std::ptr::null(), std::ptr::null_mut());
        if opened < 0 {
            return Err(ffmpeg::Error::from(opened).into());
        }
        if !header_describes_video(ctx) {
            let probed = ffmpeg::ffi::avformat_find_stream_info(ctx, std::ptr::null_mut());
            if probed < 0 {
                ffmpeg::ffi::avformat_close_input(&mut ctx);
                return Err(ffmpeg::Error::from(probed).into());
            }
        }
        Ok(ffmpeg::format::context::Input::wrap(ctx))
    }
}

/// An output container for `path`, its format guessed from the extension.
/// The path goes to FFmpeg as bytes: ffmpeg-next's `format::output` takes it
/// as UTF-8 and panics on any other name.
fn open_output(path: &Path) -> Result<ffmpeg::format::context::Output> {
    use std::os::unix::ffi::OsStrExt;
    let c_path = std::ffi::CString::new(path.as_os_str().as_bytes())?;
    let mut ctx = std::ptr::null_mut();
    // SAFETY: FFmpeg's allocate-then-open protocol on a context pointer we own until `wrap` takes it.
    unsafe {
        let allocated = ffmpeg::ffi::avformat_alloc_output_context2(&mut ctx, std::ptr::null_mut(), std::ptr::null(), c_path.as_ptr());
        if allocated < 0 {
            return Err(ffmpeg::Error::from(allocated).into());
        }
        let opened = ffmpeg::ffi::avio_open(&mut (*ctx).pb, c_path.as_ptr(), ffmpeg::ffi::AVIO_FLAG_WRITE);
        if opened < 0 {
            ffmpeg::ffi::avformat_free_context(ctx);
            return Err(ffmpeg::Error::from(opened).into());
        }
        Ok(ffmpeg::format::context::Output::wrap(ctx))
    }
}

/// Whether the container's header alone gives a video stream with its size,
/// frame rate and decoder configuration (extradata).
///
/// # Safety
/// `ctx` is an opened format context.
unsafe fn header_describes_video(ctx: *mut ffmpeg::ffi::AVFormatContext) -> bool {
    let streams = std::slice::from_raw_parts((*ctx).streams, (*ctx).nb_streams as usize);
    streams.iter().any(|&st| {
        let par = &*(*st).codecpar;
        par.codec_type == ffmpeg::ffi::AVMediaType::AVMEDIA_TYPE_VIDEO
            && par.width > 0
            && par.height > 0
            && par.extradata_size > 0
            && (*st).avg_frame_rate.num > 0
    })
}

/// Copies an RGB24 frame row by row (FFmpeg pads rows to its stride).
fn rgb_frame_to_image(frame: &ffmpeg::frame::Video) -> RgbImage {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let stride = frame.stride(0);
    let data = frame.data(0);
    let mut buf = Vec::with_capacity(w * h * 3);
    for row in 0..h {
        buf.extend_from_slice(&data[row * stride..row * stride + w * 3]);
    }
    RgbImage::from_raw(w as u32, h as u32, buf).expect("buffer size matches")
}

/// Writes RGB frames as H.264 (yuv420p) into an MP4 (or any container the
/// path's extension names) at a constant frame rate.
pub struct VideoWriter {
    output: ffmpeg::format::context::Output,
    encoder: ffmpeg::encoder::Video,
    scaler: scaling::Context,
    encoder_time_base: ffmpeg::Rational,
    stream_time_base: ffmpeg::Rational,
    width: u32,
    height: u32,
    next_pts: i64,
}

impl VideoWriter {
    /// `gop` is the keyframe interval in frames; width and height must be even.
    pub fn create(path: &Path, width: u32, height: u32, fps: u32, gop: u32) -> Result<Self> {
        init();
        if width % 2 != 0 || height % 2 != 0 {
            bail!("video size {width}x{height} must be even for yuv420p");
        }
        let mut output = open_output(path).with_context(|| format!("cannot create {}", path.display()))?;
        let codec = ffmpeg::encoder::find(ffmpeg::codec::Id::H264)
            .or_else(|| ffmpeg::encoder::find(ffmpeg::codec::Id::MPEG4))
            .ok_or_else(|| anyhow!("FFmpeg has neither an H.264 nor an MPEG-4 encoder"))?;
        let global_header = output.format().flags().contains(ffmpeg::format::Flags::GLOBAL_HEADER);
        let mut stream = output.add_stream(codec)?;
        let mut context = ffmpeg::codec::context::Context::new_with_codec(codec);
        context.set_threading(ffmpeg::codec::threading::Config::count(1));
        let mut enc = context.encoder().video()?;
        let encoder_time_base = ffmpeg::Rational::new(1, fps as i32);
        enc.set_width(width);
        enc.set_height(height);
        enc.set_format(Pixel::YUV420P);
        enc.set_time_base(encoder_time_base);
        enc.set_frame_rate(Some(ffmpeg::Rational::new(fps as i32, 1)));
        enc.set_gop(gop.max(1));
        enc.set_max_b_frames(0);
        if global_header {
            enc.set_flags(ffmpeg::codec::Flags::GLOBAL_HEADER);
        }
        let mut options = ffmpeg::Dictionary::new();
        options.set("preset", "veryfast");
        options.set("crf", "20");
        let encoder = enc.open_with(options)?;
        stream.set_parameters(&encoder);
        stream.set_time_base(encoder_time_base);
        stream.set_avg_frame_rate(ffmpeg::Rational::new(fps as i32, 1));
        stream.set_rate(ffmpeg::Rational::new(fps as i32, 1));
        output.write_header()?;
        let stream_time_base = output.stream(0).expect("stream added").time_base();
        let scaler = scaling::Context::get(
            Pixel::RGB24, width, height, Pixel::YUV420P, width, height, scaling::Flags::BILINEAR,
        )?;
        Ok(Self { output, encoder, scaler, encoder_time_base, stream_time_base, width, height, next_pts: 0 })
    }

    pub fn push(&mut self, image: &RgbImage) -> Result<()> {
        if image.width() != self.width || image.height() != self.height {
            bail!("frame is {}x{}, video is {}x{}", image.width(), image.height(), self.width, self.height);
        }
        let mut rgb = ffmpeg::frame::Video::new(Pixel::RGB24, self.width, self.height);
        let stride = rgb.stride(0);
        let row_bytes = self.width as usize * 3;
        let data = rgb.data_mut(0);
        for (row, src) in image.as_raw().chunks_exact(row_bytes).enumerate() {
            data[row * stride..row * stride + row_bytes].copy_from_slice(src);
        }
        let mut yuv = ffmpeg::frame::Video::empty();
        self.scaler.run(&rgb, &mut yuv)?;
        yuv.set_pts(Some(self.next_pts));
        self.next_pts += 1;
        self.encoder.send_frame(&yuv)?;
        self.drain()
    }

    /// Flushes the encoder and writes the container trailer.
    pub fn finish(mut self) -> Result<()> {
        self.encoder.send_eof()?;
        self.drain()?;
        self.output.write_trailer()?;
        Ok(())
    }

    fn drain(&mut self) -> Result<()> {
        let mut packet = ffmpeg::Packet::empty();
        while self.encoder.receive_packet(&mut packet).is_ok() {
            packet.set_stream(0);
            packet.set_duration(1); // one frame, so the container's duration counts the last frame
            packet.rescale_ts(self.encoder_time_base, self.stream_time_base);
            packet.write_interleaved(&mut self.output)?;
        }
        Ok(())
    }
}
