//! The lab group a session may be shared with (`session.group`): its members read the
//! rings and drive the control socket; nobody else does. Membership is the system's
//! group database (what `id <user>` shows), looked up through libc so NSS sources
//! (LDAP, sssd) count as they do for file permissions.

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::ffi::{CStr, CString};

/// A group that exists on this machine, by name and id.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LabGroup {
    pub name: String,
    pub gid: u32,
}

impl LabGroup {
    /// The group named `spec`, or numbered so; an error says which does not exist.
    pub fn resolve(spec: &str) -> Result<LabGroup, String> {
        let spec = spec.trim();
        if let Ok(gid) = spec.parse::<u32>() {
            return group_name(gid)
                .map(|name| LabGroup { name, gid })
                .ok_or_else(|| format!("no group with id {gid} on this machine"));
        }
        let c = CString::new(spec).map_err(|_| format!("{spec:?} is not a group name"))?;
        let mut buf = vec![0u8; 16 * 1024];
        // SAFETY: an all-zero `group` is a valid out-parameter for getgrnam_r.
        let mut grp: libc::group = unsafe { std::mem::zeroed() };
        let mut out: *mut libc::group = std::ptr::null_mut();
        // SAFETY: valid C string, out-structure and buffer of the stated length.
        let rc = unsafe {
            libc::getgrnam_r(
                c.as_ptr(),
                &mut grp,
                buf.as_mut_ptr().cast(),
                buf.len(),
                &mut out,
            )
        };
        if rc != 0 || out.is_null() {
            return Err(format!(
                "no group {spec:?} on this machine (`getent group {spec}` shows the groups)"
            ));
        }
        Ok(LabGroup {
            name: spec.to_owned(),
            gid: grp.gr_gid,
        })
    }

    /// Whether user `uid` belongs to this group (as its primary group or a supplementary
    /// one). Root always does: it can read every file anyway.
    pub fn has_member(&self, uid: u32) -> bool {
        in_group(uid, self.gid)
    }
}

/// Whether user `uid` belongs to group `gid` (see [`LabGroup::has_member`]).
pub fn in_group(uid: u32, gid: u32) -> bool {
    uid == 0 || groups_of(uid).contains(&gid)
}

impl Serialize for LabGroup {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.name)
    }
}

impl<'de> Deserialize<'de> for LabGroup {
    /// A name (`"forceact"`) or a number (`1001`), looked up when the rig file is read,
    /// so a group that does not exist is an error at the key that names it.
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Spec {
            Name(String),
            Id(u32),
        }
        let spec = match Spec::deserialize(d)? {
            Spec::Name(n) => n,
            Spec::Id(i) => i.to_string(),
        };
        LabGroup::resolve(&spec).map_err(serde::de::Error::custom)
    }
}

fn group_name(gid: u32) -> Option<String> {
    let mut buf = vec![0u8; 16 * 1024];
    // SAFETY: as in `resolve`.
    let mut grp: libc::group = unsafe { std::mem::zeroed() };
    let mut out: *mut libc::group = std::ptr::null_mut();
    // SAFETY: a valid out-structure and a buffer of the stated length.
    let rc =
        unsafe { libc::getgrgid_r(gid, &mut grp, buf.as_mut_ptr().cast(), buf.len(), &mut out) };
    if rc != 0 || out.is_null() {
        return None;
    }
    // SAFETY: getgrgid_r succeeded, so gr_name points at a C string inside `buf`.
    Some(
        unsafe { CStr::from_ptr(grp.gr_name) }
            .to_string_lossy()
            .into_owned(),
    )
}

/// The groups of user `uid` in the group database; empty if the user has no entry.
fn groups_of(uid: u32) -> Vec<u32> {
    let mut buf = vec![0u8; 16 * 1024];
    // SAFETY: an all-zero `passwd` is a valid out-parameter for getpwuid_r.
    let mut pw: libc::passwd = unsafe { std::mem::zeroed() };
    let mut out: *mut libc::passwd = std::ptr::null_mut();
    // SAFETY: a valid out-structure and a buffer of the stated length.
    let rc =
        unsafe { libc::getpwuid_r(uid, &mut pw, buf.as_mut_ptr().cast(), buf.len(), &mut out) };
    if rc != 0 || out.is_null() {
        return Vec::new();
    }
    let mut n: libc::c_int = 64;
    loop {
        let mut gids = vec![0 as libc::gid_t; n as usize];
        let want = n;
        // SAFETY: pw_name is a C string inside `buf`; `gids` has room for `n` entries
        // and getgrouplist writes at most that many, reporting the true count in `n`.
        let rc = unsafe { libc::getgrouplist(pw.pw_name, pw.pw_gid, gids.as_mut_ptr(), &mut n) };
        if rc >= 0 {
            gids.truncate(n.max(0) as usize);
            return gids;
        }
        if n <= want {
            n = want * 2;
        }
        if n > 65_536 {
            return Vec::new();
        }
    }
}

// The group database is libc's NSS: not something Miri can run.
#[cfg(all(test, not(miri)))]
mod tests {
    use super::*;

    #[test]
    fn this_users_primary_group_resolves_by_name_and_number() {
        // SAFETY: getegid/geteuid cannot fail.
        let (gid, uid) = unsafe { (libc::getegid(), libc::geteuid()) };
        let by_id = LabGroup::resolve(&gid.to_string()).unwrap();
        assert_eq!(by_id.gid, gid);
        let by_name = LabGroup::resolve(&by_id.name).unwrap();
        assert_eq!(by_name, by_id);
        assert!(by_name.has_member(uid));
    }

    #[test]
    fn a_missing_group_is_an_error_naming_it() {
        let e = LabGroup::resolve("no-such-group-forceact").unwrap_err();
        assert!(e.contains("no-such-group-forceact"), "{e}");
        assert!(LabGroup::resolve("4000000000").is_err());
    }

    #[test]
    fn a_user_without_an_entry_belongs_to_no_group() {
        let g = LabGroup::resolve(&unsafe { libc::getegid() }.to_string()).unwrap();
        assert!(!g.has_member(3_999_999_999));
    }
}
